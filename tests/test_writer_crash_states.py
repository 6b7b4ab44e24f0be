"""A kill right after each step of the writer's publish sequence: stock LeRobotDataset loads the dataset correctly
or refuses it, never wrong; `check` fails exactly when stock loading is not correct; repair brings back every
committed episode. Also the states an earlier writer left (temporary files beside the data, info.json behind the
episodes metadata, an unreferenced data file): stock lerobot misreads those, check fails and repair fixes them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_writer_durability import PENCIL, make_frames

from tasa_data.datasets import durable, sidecar, stock_view
from tasa_data.datasets.appender import PUBLISH_ORDER
from tasa_data.datasets.check import check_dataset
from tasa_data.datasets.repair import repair
from tasa_data.datasets.sidecar import EpisodeRecord
from tasa_data.datasets.writer import DatasetWriter

LENGTHS = (12, 9)  # the episodes committed before the kill
NEW = 17  # the episode being saved when the kill comes
NEW_SEED = 7


class _Killed(BaseException):
    """Stands in for SIGKILL: nothing after it runs, no cleanup."""


def _committed(root: Path, n: int = len(LENGTHS)) -> None:
    with DatasetWriter(root, "pencil") as w:
        for i in range(n):
            w.write_episode(make_frames(LENGTHS[i], seed=i), EpisodeRecord(0, "pencil", dict(PENCIL)))


def _save_killed_after(root: Path, monkeypatch: pytest.MonkeyPatch, k: int) -> list[str]:
    """Save one episode (a new task string, with ground truth) and die right after its k-th step; the steps done.

    The steps: every file publication (`durable.publish`), the sidecar append and the journal's removal.
    """
    steps: list[str] = []
    real_publish, real_append, real_unlink = durable.publish, sidecar.append_episode, Path.unlink
    journal_dir = (root / sidecar.JOURNAL_DIR).resolve()

    def step(name: str) -> None:
        if len(steps) == k:
            raise _Killed(f"killed before {name}")
        steps.append(name)

    def publish(tmp: Path, path: Path) -> None:
        step(path.relative_to(root).as_posix())
        real_publish(tmp, path)

    def append(r: Path, record: EpisodeRecord) -> None:
        step("sidecar record")
        real_append(r, record)

    def unlink(self: Path, missing_ok: bool = False) -> None:
        if self.resolve().parent == journal_dir:
            step("journal removed")
        real_unlink(self, missing_ok=missing_ok)

    w = DatasetWriter(root, "pencil").open()
    monkeypatch.setattr(durable, "publish", publish)
    monkeypatch.setattr(sidecar, "append_episode", append)
    monkeypatch.setattr(Path, "unlink", unlink)
    gt = {"self_force": np.ones((NEW, 3), dtype=np.float32)}
    try:
        w.write_episode(
            make_frames(NEW, seed=NEW_SEED, task_string="a new task string"),
            EpisodeRecord(0, "pencil", {"diameter": 2.0, "angle": 20}),
            gt,
        )
    except _Killed:
        pass
    finally:
        monkeypatch.undo()
        w._release_lock()  # the process is gone: its lock goes with it
    return steps


def _stock_outcome(root: Path, lengths: list[int], seeds: list[int]) -> str:
    """'correct' (one of the allowed episode lists: all frames in order), 'refused' (raises), or 'wrong: ...'."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        ds = LeRobotDataset(f"local/{root.name}", root=root)
        n, frames = ds.num_episodes, ds.num_frames
        first = ds[0] if frames else None
        last = ds[frames - 1] if frames else None
        table = ds.hf_dataset.with_format("numpy")
        marker = np.stack(table["observation.state"])[:, 0].astype(int)
        episode = np.asarray(table["episode_index"]).astype(int)
    except Exception as e:
        return f"refused ({type(e).__name__})"
    for m in (len(lengths) - 1, len(lengths)):  # before or after the commit of the episode being saved
        want = [1000 * s + f for s, t in zip(seeds[:m], lengths[:m], strict=True) for f in range(t)]
        want_ep = [i for i, t in enumerate(lengths[:m]) for _ in range(t)]
        if (
            n == m
            and frames == len(want)
            and marker.tolist() == want
            and episode.tolist() == want_ep
            and first is not None
            and last is not None
            and int(first["episode_index"]) == 0
            and int(first["frame_index"]) == 0
            and int(first["observation.state"][0]) == want[0]
            and int(last["observation.state"][0]) == want[-1]
        ):
            return "correct"
    return f"wrong: {n} episodes, {frames} frames, ds[0] of episode {first and int(first['episode_index'])}"


# Journal, tasks.parquet (a new task), episodes metadata, stats.json, info.json, data file (the commit point),
# ground truth, sidecar record, journal removed.
STEPS = 9


def test_the_publish_sequence_is_the_documented_one(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    _committed(root)
    steps = _save_killed_after(root, monkeypatch, STEPS + 1)
    assert steps == [
        "meta/tasa/journal/episode_000002.npz",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-002.parquet",
        "meta/stats.json",
        "meta/info.json",
        "data/chunk-000/file-002.parquet",
        "meta/tasa/ground_truth/episode_000002.npz",
        "sidecar record",
        "journal removed",
    ]
    assert PUBLISH_ORDER[1:] == ("tasks.parquet", "episodes metadata", "stats.json", "info.json", "data file")
    # Nothing is ever staged where stock lerobot (or its tools) look.
    assert not stock_view.stray_files(root)
    assert not [p for p in root.rglob(f"{durable.STAGING_PREFIX}*")]


@pytest.mark.parametrize("committed", [len(LENGTHS), 0])
@pytest.mark.parametrize("k", range(STEPS + 1))
def test_a_kill_right_after_each_step(tmp_path, monkeypatch, k, committed):
    root = tmp_path / "ds"
    _committed(root, committed)
    steps = _save_killed_after(root, monkeypatch, k)
    assert len(steps) == k
    lengths, seeds = [*LENGTHS[:committed], NEW], [*range(committed), NEW_SEED]

    outcome = _stock_outcome(root, lengths, seeds)
    assert not outcome.startswith("wrong"), (steps, outcome)
    if committed == 0 and k < 6:  # nothing committed yet: stock lerobot refuses a dataset with no episode
        assert outcome.startswith("refused"), (steps, outcome)
    if committed and k == 5:  # info.json announces the episode, its data file is not there yet
        assert outcome.startswith("refused"), (steps, outcome)
    report = check_dataset(root)
    assert report.ok == (outcome == "correct"), (steps, outcome, report.problems)
    if not report.ok and not (committed == 0 and k == 0):  # (that one is just empty: nothing was saved)
        assert any("tasa-dataset repair" in p for p in report.problems), report.problems

    fixed = repair(root)
    if 0 < k < STEPS:
        assert fixed.changed
    n = committed + (1 if k >= 1 else 0)  # once the journal is published the episode is saved
    if n == 0:  # killed before anything was saved into a new dataset: still empty (which stock lerobot refuses)
        assert not list((root / durable.STAGING_DIR).iterdir())
        return
    report = check_dataset(root)
    assert report.ok and not report.warnings, (steps, report.problems, report.warnings)
    assert _stock_outcome(root, [*lengths[:n], 0], [*seeds[:n], 0]) == "correct"
    assert [r.episode_index for r in sidecar.read_episodes(root)] == list(range(n))
    # Nothing deleted: staged files of the killed save are in the quarantine, the staging folder is empty.
    assert not list((root / durable.STAGING_DIR).iterdir())
    if 0 < k < 6:  # the staged data file was waiting for its publication
        assert any("data_chunk-000_file" in q for q in fixed.quarantined_temp), fixed
        assert (root / sidecar.QUARANTINE_DIR / durable.STAGING_DIR).is_dir()
    assert not repair(root).changed


def test_a_kill_with_a_camera_after_the_video_and_after_info_json(tmp_path, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from test_record_camera import KEY, SPEC, camera_frames

    for stop_before, refused in (("episodes", False), ("data", True)):
        root = tmp_path / f"before_{stop_before}"
        with DatasetWriter(root, "pencil", cameras=[SPEC]) as w:
            w.write_episode(camera_frames(5, seed=0), EpisodeRecord(0, "pencil", dict(PENCIL)))
        w = DatasetWriter(root, "pencil", cameras=[SPEC]).open()

        def publish(
            tmp: Path, path: Path, root: Path = root, stop_before: str = stop_before, real_publish=durable.publish
        ) -> None:
            parts = path.relative_to(root).parts
            if parts[0 if stop_before == "data" else 1] == stop_before:
                raise _Killed(path.name)
            real_publish(tmp, path)

        monkeypatch.setattr(durable, "publish", publish)
        with pytest.raises(_Killed):
            w.write_episode(camera_frames(6, seed=1), EpisodeRecord(0, "pencil", dict(PENCIL)))
        monkeypatch.undo()
        w._release_lock()
        assert (root / "videos" / KEY / "chunk-000" / "file-001.mp4").is_file()  # the video is in place
        try:
            ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")
            outcome = "correct" if (ds.num_episodes, ds.num_frames) == (1, 5) and ds[4] is not None else "wrong"
        except Exception:
            outcome = "refused"
        assert outcome == ("refused" if refused else "correct")
        assert check_dataset(root).ok == (not refused)
        report = repair(root)
        assert report.replayed == [1] and any(q.endswith(".mp4") for q in report.quarantined)
        assert check_dataset(root).ok
        ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")
        assert ds.num_episodes == 2 and ds.num_frames == 11 and ds[10][KEY].shape[0] == 3


# ----- states an earlier writer left behind (it staged beside the published file, and published info.json last)


def _dataset_with_an_uncommitted_third_data_file(tmp_path: Path) -> tuple[Path, Path]:
    """A 2-episode dataset, and the data file a third episode had (as an earlier writer published it first)."""
    full = tmp_path / "full"
    _committed(full)
    with DatasetWriter(full, "pencil") as w:
        w.write_episode(make_frames(NEW, seed=NEW_SEED), EpisodeRecord(0, "pencil", dict(PENCIL)))
    root = tmp_path / "ds"
    _committed(root)
    return root, full / "data" / "chunk-000" / "file-002.parquet"


def _fails_then_repaired(root: Path, quarantined: str) -> None:
    report = check_dataset(root)
    assert not report.ok and any("tasa-dataset repair" in p for p in report.problems), report.problems
    fixed = repair(root)
    assert quarantined in fixed.quarantined + fixed.quarantined_temp, fixed
    assert (root / sidecar.QUARANTINE_DIR / quarantined).exists()  # moved, never deleted
    assert check_dataset(root).ok
    assert _stock_outcome(root, [*LENGTHS, 0], [0, 1, 0]) == "correct"


def test_an_old_complete_temporary_data_file_made_stock_misindex_every_frame(tmp_path):
    root, third = _dataset_with_an_uncommitted_third_data_file(tmp_path)
    tmp = root / "data" / "chunk-000" / f"{durable.STAGING_PREFIX}4242-file-002.parquet"
    shutil.copy(third, tmp)
    outcome = _stock_outcome(root, [*LENGTHS, 0], [0, 1, 0])
    assert outcome.startswith("wrong") and "ds[0] of episode 2" in outcome  # the bug this guards against
    _fails_then_repaired(root, tmp.relative_to(root).as_posix())


def test_an_old_torn_temporary_data_file_made_stock_fail(tmp_path):
    root, third = _dataset_with_an_uncommitted_third_data_file(tmp_path)
    tmp = root / "data" / "chunk-000" / f"{durable.STAGING_PREFIX}4242-file-002.parquet"
    tmp.write_bytes(third.read_bytes()[:300])
    assert _stock_outcome(root, [*LENGTHS, 0], [0, 1, 0]).startswith("refused")
    _fails_then_repaired(root, tmp.relative_to(root).as_posix())


def test_an_old_temporary_episodes_metadata_file_is_caught(tmp_path):
    root, _ = _dataset_with_an_uncommitted_third_data_file(tmp_path)
    meta = root / "meta" / "episodes" / "chunk-000"
    tmp = meta / f"{durable.STAGING_PREFIX}4242-file-002.parquet"
    shutil.copy(meta / "file-001.parquet", tmp)
    _fails_then_repaired(root, tmp.relative_to(root).as_posix())


def test_an_unreferenced_published_data_file_makes_a_wrong_count(tmp_path):
    root, third = _dataset_with_an_uncommitted_third_data_file(tmp_path)
    shutil.copy(third, root / "data" / "chunk-000" / "file-002.parquet")
    assert _stock_outcome(root, [*LENGTHS, 0], [0, 1, 0]).startswith("wrong")
    _fails_then_repaired(root, "data/chunk-000/file-002.parquet")


def test_info_json_one_episode_behind_the_episodes_metadata(tmp_path):
    root = tmp_path / "ds"
    _committed(root)
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["total_episodes"], info["total_frames"] = 1, LENGTHS[0]
    info["splits"] = {"train": "0:1"}
    info_path.write_text(json.dumps(info, indent=4))
    outcome = _stock_outcome(root, [*LENGTHS, 0], [0, 1, 0])
    assert outcome.startswith(f"wrong: 1 episodes, {LENGTHS[0]} frames"), outcome  # stock sees 1 of 2 episodes
    report = check_dataset(root)
    assert not report.ok and any("tasa-dataset repair" in p for p in report.problems), report.problems
    fixed = repair(root)
    assert fixed.metadata_rebuilt
    assert check_dataset(root).ok
    assert _stock_outcome(root, [*LENGTHS, 0], [0, 1, 0]) == "correct"


def test_old_staged_leftovers_outside_the_stock_globs_are_quarantined_too(tmp_path):
    root = tmp_path / "ds"
    _committed(root)
    encoder = root / "videos" / f"{durable.STAGING_PREFIX}4242-encode"
    encoder.mkdir(parents=True)
    (encoder / "partial.mp4").write_bytes(b"\0" * 10)
    info_tmp = root / "meta" / f"{durable.STAGING_PREFIX}4242-info.json"
    info_tmp.write_text("{")
    sidecar_tmp = root / sidecar.SIDECAR_DIR / ".episodes.jsonl.tmp-4242"
    sidecar_tmp.write_text("{")
    report = check_dataset(root)
    assert report.ok and any("temporary file" in w for w in report.warnings), report.warnings  # stock reads none
    fixed = repair(root)
    assert {p.relative_to(root).as_posix() for p in (encoder, info_tmp)} <= set(fixed.quarantined_temp)
    for p in (encoder, info_tmp, sidecar_tmp):
        assert not p.exists() and (root / sidecar.QUARANTINE_DIR / p.relative_to(root)).exists()
    assert check_dataset(root).ok and not check_dataset(root).warnings


# ----- a group commit (DatasetWriter.write_episodes): killed after each of its steps

GROUP_LENGTHS = (17, 5, 11)  # the episodes of the group being saved
GROUP_SEEDS = (7, 8, 9)


def _save_group_killed_after(root: Path, monkeypatch: pytest.MonkeyPatch, k: int) -> list[str]:
    """Save a group of three episodes (a new task string, with ground truth) and die right after its k-th step.

    The steps: every file publication (`durable.publish`), each ground-truth file's rename, the sidecar records'
    append and the journal's removal.
    """
    import os

    from tasa_data.datasets import journal

    steps: list[str] = []
    real_publish, real_append, real_unlink, real_replace = (
        durable.publish,
        journal._append_records,
        Path.unlink,
        os.replace,
    )
    journal_dir = (root / sidecar.JOURNAL_DIR).resolve()
    gt_dir = (root / sidecar.GROUND_TRUTH_DIR).resolve()

    def step(name: str) -> None:
        if len(steps) == k:
            raise _Killed(f"killed before {name}")
        steps.append(name)

    def publish(tmp: Path, path: Path) -> None:
        step(path.relative_to(root).as_posix())
        real_publish(tmp, path)

    def append(r: Path, records: list[EpisodeRecord]) -> None:
        step("sidecar records")
        real_append(r, records)

    def unlink(self: Path, missing_ok: bool = False) -> None:
        if self.resolve().parent == journal_dir:
            step("journal removed")
        real_unlink(self, missing_ok=missing_ok)

    def replace(src: object, dst: object) -> None:
        if Path(str(dst)).resolve().parent == gt_dir:
            step(Path(str(dst)).relative_to(root).as_posix())
        real_replace(src, dst)

    w = DatasetWriter(root, "pencil").open()
    monkeypatch.setattr(durable, "publish", publish)
    monkeypatch.setattr(journal, "_append_records", append)
    monkeypatch.setattr(Path, "unlink", unlink)
    monkeypatch.setattr(os, "replace", replace)
    items = []
    for i, (n, seed) in enumerate(zip(GROUP_LENGTHS, GROUP_SEEDS, strict=True)):
        frames = make_frames(n, seed=seed, task_string="a new task string" if i == 1 else "insert a lead")
        gt = {"self_force": np.full((n, 3), float(seed), dtype=np.float32)}
        items.append((frames, EpisodeRecord(0, "pencil", {"diameter": 2.0, "angle": 20}), gt))
    try:
        w.write_episodes(items)
    except _Killed:
        pass
    finally:
        monkeypatch.undo()
        w._release_lock()
    return steps


# Journal, tasks.parquet (a new task), episodes metadata, stats.json, info.json, data file (the commit point),
# three ground-truth files, the sidecar records, journal removed.
GROUP_STEPS = 11
GROUP_COMMIT = 6  # steps done when the group is committed


def test_the_group_publish_sequence(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    _committed(root)
    steps = _save_group_killed_after(root, monkeypatch, GROUP_STEPS + 1)
    assert steps == [
        "meta/tasa/journal/episode_000002_to_000004.npz",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-002.parquet",
        "meta/stats.json",
        "meta/info.json",
        "data/chunk-000/file-002.parquet",
        "meta/tasa/ground_truth/episode_000002.npz",
        "meta/tasa/ground_truth/episode_000003.npz",
        "meta/tasa/ground_truth/episode_000004.npz",
        "sidecar records",
        "journal removed",
    ]
    assert not stock_view.stray_files(root)
    assert not [p for p in root.rglob(f"{durable.STAGING_PREFIX}*")]


def _group_outcome(root: Path, committed: int) -> str:
    """'before' (the committed episodes only), 'after' (and the whole group), 'refused', or 'wrong: ...'."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        ds = LeRobotDataset(f"local/{root.name}", root=root)
        table = ds.hf_dataset.with_format("numpy")
        marker = np.stack(table["observation.state"])[:, 0].astype(int).tolist() if ds.num_frames else []
        last = ds[ds.num_frames - 1] if ds.num_frames else None
    except Exception as e:
        return f"refused ({type(e).__name__})"
    lengths = [*LENGTHS[:committed], *GROUP_LENGTHS]
    seeds = [*range(committed), *GROUP_SEEDS]
    for name, m in (("before", committed), ("after", committed + len(GROUP_LENGTHS))):
        want = [1000 * s + f for s, t in zip(seeds[:m], lengths[:m], strict=True) for f in range(t)]
        if ds.num_episodes == m and marker == want and (last is None or int(last["observation.state"][0]) == want[-1]):
            return name
    return f"wrong: {ds.num_episodes} episodes, {ds.num_frames} frames"


# Every step over a dataset with episodes; over a new dataset the steps where its outcome changes.
@pytest.mark.parametrize(
    ("committed", "k"),
    [(len(LENGTHS), k) for k in range(GROUP_STEPS + 1)] + [(0, k) for k in (0, 1, GROUP_COMMIT - 1, GROUP_COMMIT, 9)],
)
def test_a_kill_right_after_each_step_of_a_group_commit(tmp_path, monkeypatch, k, committed):
    root = tmp_path / "ds"
    _committed(root, committed)
    steps = _save_group_killed_after(root, monkeypatch, k)
    assert len(steps) == k

    outcome = _group_outcome(root, committed)
    assert not outcome.startswith("wrong"), (steps, outcome)
    if k >= GROUP_COMMIT:  # committed: the whole group is there, before any repair
        assert outcome == "after", (steps, outcome)
    elif committed and k != GROUP_COMMIT - 1:  # every earlier episode, none of the group
        assert outcome == "before", (steps, outcome)
    else:  # info.json announces the group before its data file (or nothing is committed yet): refused
        assert outcome.startswith("refused"), (steps, outcome)
    report = check_dataset(root)
    assert report.ok == (outcome in ("before", "after")), (steps, outcome, report.problems)

    fixed = repair(root)
    n_group = len(GROUP_LENGTHS)
    if k == 0:  # killed before the journal: the group was never saved
        assert not fixed.replayed and not fixed.completed
        if committed:
            assert _group_outcome(root, committed) == "before"
        return
    # Once the journal is published the group is saved: replayed whole, or (committed) finished whole.
    if k < GROUP_COMMIT:
        assert fixed.replayed == list(range(committed, committed + n_group)), fixed
    elif k < GROUP_STEPS:
        assert fixed.completed == list(range(committed, committed + n_group)), fixed
    assert _group_outcome(root, committed) == "after"
    report = check_dataset(root)
    assert report.ok and not report.warnings, (steps, report.problems, report.warnings)
    assert [r.episode_index for r in sidecar.read_episodes(root)] == list(range(committed + n_group))
    for i, seed in enumerate(GROUP_SEEDS):
        gt = sidecar.load_ground_truth(root, committed + i)
        assert gt["self_force"].shape == (GROUP_LENGTHS[i], 3) and float(gt["self_force"][0, 0]) == seed
    assert not list((root / sidecar.JOURNAL_DIR).iterdir())
    assert not list((root / durable.STAGING_DIR).iterdir())
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["total_tasks"] == 2 and info["total_episodes"] == committed + n_group
    assert not repair(root).changed
