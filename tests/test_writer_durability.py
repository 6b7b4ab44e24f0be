"""The durable dataset writer: stock-loadable after every episode, resumable, repaired after a kill anywhere."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from tasa_data.datasets import durable, sidecar
from tasa_data.datasets.errors import DatasetBusyError, DatasetWriterError
from tasa_data.datasets.repair import repair
from tasa_data.datasets.sidecar import EpisodeRecord, load_ground_truth
from tasa_data.datasets.writer import AsyncEpisodeWriter, DatasetWriter
from tasa_data.hand import DEFAULT_PROFILE, TIMING_STREAMS, timing_key

PENCIL = {"diameter": 0.7, "angle": -20}


def make_frames(T: int, seed: int, task_string: str = "insert a lead") -> dict:
    """Frames whose first state value encodes (seed, frame) so episodes can be told apart after reload."""
    rng = np.random.default_rng(seed)
    p = DEFAULT_PROFILE
    state = rng.normal(size=(T, p.n_joints)).astype(np.float32)
    state[:, 0] = 1000 * seed + np.arange(T)
    tick = 10**12 + np.arange(T, dtype=np.int64) * 100_000_000
    frames = {
        "observation.state": state,
        "observation.tactile": rng.normal(size=(T, p.n_tactile)).astype(np.float32),
        "action": state + np.float32(0.01),
        "task": task_string,
    }
    for i, s in enumerate(TIMING_STREAMS):
        frames[timing_key(s)] = (tick - i * 1000).reshape(T, 1)
    return frames


def load(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root)


def episode_markers(ds) -> dict[int, list[int]]:
    """episode index -> the seeds found in its frames (from the marker in observation.state[:, 0])."""
    table = ds.hf_dataset.with_format("numpy")
    ep = np.asarray(table["episode_index"])
    state0 = np.stack(table["observation.state"])[:, 0]
    return {int(e): sorted({int(v) // 1000 for v in state0[ep == e]}) for e in np.unique(ep)}


def test_episodes_load_with_stock_lerobot_after_every_save_and_resume(tmp_path):
    root = tmp_path / "pencil"
    lengths = [40, 25, 33]
    with DatasetWriter(root, "pencil", fps=10) as w:
        for i, T in enumerate(lengths[:2]):
            gt = {"contact": np.zeros((T, DEFAULT_PROFILE.n_tips), dtype=bool)} if i == 0 else None
            idx = w.write_episode(make_frames(T, seed=i), EpisodeRecord(0, "pencil", dict(PENCIL)), gt)
            assert idx == i
        assert w.num_episodes == 2
    ds = load(root)
    assert ds.num_episodes == 2 and ds.num_frames == sum(lengths[:2])

    # Resuming is the normal path: a new session appends to the same dataset.
    with DatasetWriter(root, "pencil", fps=10) as w:
        assert w.num_episodes == 2
        w.write_episode(make_frames(lengths[2], seed=2), EpisodeRecord(0, "pencil", {"diameter": 0.9, "angle": 0}))
    ds = load(root)
    assert ds.fps == 10
    assert ds.num_episodes == 3 and ds.num_frames == sum(lengths)
    for key, ft in DEFAULT_PROFILE.feature_spec().items():
        assert ds.features[key]["shape"] == tuple(ft["shape"]) and ds.features[key]["dtype"] == ft["dtype"]
    assert episode_markers(ds) == {0: [0], 1: [1], 2: [2]}
    item = ds[lengths[0]]  # first frame of episode 1
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 0
    assert int(item[timing_key("tick")]) == 10**12
    assert item["task"] == "insert a lead"

    records = sidecar.read_episodes(root)
    assert [(r.episode_index, r.length, r.split) for r in records] == [
        (0, 40, "train"),
        (1, 25, "train"),
        (2, 33, "test"),
    ]
    assert records[2].condition == {"diameter": 0.9, "angle": 0}
    assert sidecar.read_dataset_info(root)["profile"] == DEFAULT_PROFILE.to_dict()
    assert load_ground_truth(root, 0)["contact"].shape == (40, DEFAULT_PROFILE.n_tips)
    assert load_ground_truth(root, 1) == {}
    assert not list((root / sidecar.JOURNAL_DIR).glob("*.npz"))
    assert not repair(root).changed


def test_self_touch_split_follows_the_episode_index(tmp_path):
    root = tmp_path / "st"
    with DatasetWriter(root, "self_touch") as w:
        for i in range(10):
            w.write_episode(make_frames(3, seed=i), EpisodeRecord(0, "self_touch"))
    splits = [r.split for r in sidecar.read_episodes(root)]
    assert splits == ["train"] * 9 + ["test"]


class _Killed(BaseException):
    """Stands in for SIGKILL: nothing after it runs, no cleanup."""


def _kill_at(monkeypatch, step: int):
    """Make the step-th file publication (or the sidecar append, step 0) die before it happens."""
    calls = {"n": 0}
    real_publish = durable.publish

    def publish(tmp, path):
        calls["n"] += 1
        if calls["n"] == step:
            raise _Killed(f"killed before publishing {path.name}")
        real_publish(tmp, path)

    monkeypatch.setattr(durable, "publish", publish)
    if step == 0:

        def append(root, record):
            raise _Killed("killed before the sidecar append")

        monkeypatch.setattr(sidecar, "append_episode", append)
    return calls


# Publications in write_episode with a new task and ground truth: journal, tasks, episodes metadata, stats,
# info, data (the commit point), ground truth; step 0 kills at the sidecar append after all of them.
@pytest.mark.parametrize("step", [1, 2, 3, 4, 5, 6, 7, 0])
def test_kill_at_any_point_loses_at_most_the_episode_in_progress(tmp_path, monkeypatch, step):
    root = tmp_path / "ds"
    with DatasetWriter(root, "pencil") as w:
        for i in range(2):
            w.write_episode(make_frames(12, seed=i), EpisodeRecord(0, "pencil", dict(PENCIL)))
    w = DatasetWriter(root, "pencil").open()
    _kill_at(monkeypatch, step)
    frames = make_frames(17, seed=7, task_string="a new task string")
    gt = {"self_force": np.ones((17, DEFAULT_PROFILE.n_tactile), dtype=np.float32)}
    with pytest.raises(_Killed):
        w.write_episode(frames, EpisodeRecord(0, "pencil", {"diameter": 2.0, "angle": 20}), gt)
    monkeypatch.undo()
    w._release_lock()  # the process is gone: its lock goes with it

    with DatasetWriter(root, "pencil") as w2:  # restart: open() repairs
        report = w2.last_repair
        assert report is not None and report.changed
        expected = 2 if step == 1 else 3  # once the journal is published the episode is saved
        assert w2.num_episodes == expected
        w2.write_episode(make_frames(5, seed=9), EpisodeRecord(0, "pencil", dict(PENCIL)))
    ds = load(root)
    markers = episode_markers(ds)
    if step == 1:
        assert markers == {0: [0], 1: [1], 2: [9]}
        assert ds.num_frames == 12 + 12 + 5
    else:
        assert markers == {0: [0], 1: [1], 2: [7], 3: [9]}
        assert ds.num_frames == 12 + 12 + 17 + 5
        assert load_ground_truth(root, 2)["self_force"].shape == (17, DEFAULT_PROFILE.n_tactile)
        assert ds[24]["task"] == "a new task string"
    records = sidecar.read_episodes(root)
    assert [r.episode_index for r in records] == list(range(ds.num_episodes))
    assert not list((root / sidecar.JOURNAL_DIR).glob("*.npz"))
    assert json.loads((root / "meta" / "info.json").read_text())["total_frames"] == ds.num_frames


def test_repair_trims_a_torn_sidecar_line_and_quarantines_stray_files(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, "pencil") as w:
        w.write_episode(make_frames(8, seed=1), EpisodeRecord(0, "pencil", dict(PENCIL)))
    with open(sidecar.episodes_path(root), "a") as f:
        f.write('{"episode_index": 1, "task": "pen')  # torn by a kill
    stray = root / "data" / "chunk-000" / "file-001.parquet"
    stray.write_bytes(b"PAR1 half a file")
    report = repair(root)
    assert report.changed and report.sidecar_dropped and "data/chunk-000/file-001.parquet" in report.quarantined
    assert (root / sidecar.QUARANTINE_DIR / "data" / "chunk-000" / "file-001.parquet").exists()
    assert [r.episode_index for r in sidecar.read_episodes(root)] == [0]
    assert load(root).num_frames == 8
    assert not repair(root).changed


def test_second_writer_on_the_same_dataset_is_refused(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, "pencil"), pytest.raises(DatasetBusyError, match="another process"):
        DatasetWriter(root, "pencil").open()
    DatasetWriter(root, "pencil").open().close()


def test_resume_with_another_task_or_fps_is_refused(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, "pencil") as w:
        w.write_episode(make_frames(3, seed=0), EpisodeRecord(0, "pencil", dict(PENCIL)))
    with pytest.raises(DatasetWriterError, match="task 'pencil'"):
        DatasetWriter(root, "coin").open()
    with pytest.raises(DatasetWriterError, match="fps 10"):
        DatasetWriter(root, "pencil", fps=20).open()


def test_bad_frames_and_records_are_refused_and_nothing_is_written(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, "pencil") as w:
        bad = make_frames(4, seed=0)
        bad["observation.tactile"] = bad["observation.tactile"][:, :-3]
        with pytest.raises(ValueError, match=r"observation.tactile.*shape"):
            w.write_episode(bad, EpisodeRecord(0, "pencil", dict(PENCIL)))
        nan = make_frames(4, seed=0)
        nan["action"][1, 0] = np.nan
        with pytest.raises(ValueError, match="NaN"):
            w.write_episode(nan, EpisodeRecord(0, "pencil", dict(PENCIL)))
        with pytest.raises(ValueError, match="valid values"):
            w.write_episode(make_frames(4, seed=0), EpisodeRecord(0, "pencil", {"diameter": 0.5, "angle": 0}))
        with pytest.raises(ValueError, match="record.task"):
            w.write_episode(make_frames(4, seed=0), EpisodeRecord(0, "coin", {}))
        assert w.num_episodes == 0
    assert sidecar.read_episodes(root) == []


def test_async_writer_writes_on_its_own_thread(tmp_path):
    root = tmp_path / "ds"
    seen_threads = []
    saved = []

    def on_saved(index, record):
        seen_threads.append(threading.current_thread().name)
        saved.append(index)

    with AsyncEpisodeWriter(DatasetWriter(root, "pencil"), on_saved=on_saved) as aw:
        futures = [aw.submit(make_frames(6, seed=i), EpisodeRecord(0, "pencil", dict(PENCIL))) for i in range(3)]
        bad = aw.submit({"task": "x"}, EpisodeRecord(0, "pencil", dict(PENCIL)))
        assert aw.flush(timeout=60)
        assert [f.result() for f in futures] == [0, 1, 2]
        with pytest.raises(ValueError):
            bad.result()
    assert saved == [0, 1, 2] and set(seen_threads) == {"dataset-writer"}
    assert load(root).num_episodes == 3


def test_tasa_dataset_info_check_and_repair(tmp_path, capsys):
    from tasa_data.datasets.cli import main as dataset_main

    root = tmp_path / "ds"
    with DatasetWriter(root, "pencil") as w:
        w.write_episode(make_frames(6, seed=0), EpisodeRecord(0, "pencil", dict(PENCIL)))
        w.write_episode(make_frames(4, seed=1), EpisodeRecord(0, "pencil", {"diameter": 0.9, "angle": 0}))
    assert dataset_main(["info", f"--root={root}", "--json=true"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["episodes"] == 2 and info["frames"] == 10
    assert {(g["condition"], g["split"], g["episodes"]) for g in info["groups"]} == {
        ("diameter=0.7 angle=-20", "train", 1),
        ("diameter=0.9 angle=0", "test", 1),
    }
    assert dataset_main(["check", f"--root={root}"]) == 0
    assert "OK" in capsys.readouterr().out

    records = sidecar.read_episodes(root)
    records[1].split = "train"  # disagrees with the catalogue: the recorded split is the truth, a warning
    sidecar.write_episodes(root, records)
    assert dataset_main(["check", f"--root={root}"]) == 0
    out = capsys.readouterr().out
    assert "OK" in out and "other than the catalogue's" in out
    assert dataset_main(["repair", f"--root={root}"]) == 0
    assert "nothing to repair" in capsys.readouterr().out
    assert dataset_main(["check", f"--root={tmp_path / 'missing'}"]) == 2
