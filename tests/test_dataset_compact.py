"""`tasa-dataset compact`: per-episode files into lerobot's chunked layout, crash-safe, on every tool's path."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from dataset_factory import Spec, load_stock, make_dataset, markers

from tasa_data.datasets import atomic, compact, curate, merge, resample, sidecar
from tasa_data.datasets.check import check_dataset
from tasa_data.datasets.export import export_npz, import_npz
from tasa_data.datasets.loading import load_episodes
from tasa_data.datasets.repair import repair
from tasa_data.datasets.sidecar import load_ground_truth
from tasa_data.datasets.writer import DatasetWriter

PENCIL = [{"diameter": d, "angle": a} for d in (0.7, 0.9) for a in (-20, 0, 20)]
REPO = Path(__file__).resolve().parent.parent


def _specs(n: int = 10) -> list[Spec]:
    return [Spec(PENCIL[i % len(PENCIL)], source_id=i + 1, length=12 + 3 * i) for i in range(n)]


def _set_limits(root: Path, data_mb: float = 0.04) -> None:
    """Small file limits (meta/info.json, as lerobot reads them) so that a few episodes fill a file."""
    info = json.loads((root / "meta" / "info.json").read_text())
    info["data_files_size_in_mb"] = data_mb
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))


def _dataset(tmp_path: Path, name: str = "pencil", n: int = 10, fps: int = 10) -> Path:
    root = tmp_path / name
    make_dataset(root, "pencil", _specs(n), fps=fps, ground_truth=True)
    _set_limits(root)
    return root


def _frames(root: Path) -> list[dict]:
    ds = load_stock(root)
    return [ds[i] for i in range(ds.num_frames)]


def _same(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for i, (fa, fb) in enumerate(zip(a, b, strict=True)):
        assert set(fa) == set(fb), i
        for k, v in fa.items():
            assert torch.equal(v, fb[k]) if isinstance(v, torch.Tensor) else v == fb[k], (i, k)


def _files(root: Path, where: str = "data") -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in (root / where).glob("*/*.parquet"))


def _quiet(_line: str) -> None:
    pass


def test_compacted_dataset_loads_with_stock_lerobot_with_every_frame_equal(tmp_path):
    root = _dataset(tmp_path)
    before = _frames(root)
    arrays_before = load_episodes(root, split=None)
    records_before = sidecar.read_episodes(root)
    truth_before = [load_ground_truth(root, e)["contact"] for e in range(10)]
    assert len(_files(root)) == 10 and len(_files(root, "meta/episodes")) == 10

    result = compact.compact_dataset(root, report=_quiet)

    assert result.changed
    data = _files(root)
    assert 1 < len(data) < 10, data  # bounded by data_files_size_in_mb: several episodes per file
    assert len(_files(root, "meta/episodes")) < 10  # the same limit bounds the episodes metadata
    _same(before, _frames(root))
    ds = load_stock(root)
    locations = [(int(e["data/chunk_index"]), int(e["data/file_index"])) for e in ds.meta.episodes]
    assert locations == sorted(locations) and len(set(locations)) == len(data)
    import pyarrow.parquet as pq

    for rel in data:  # row groups of whole episodes; files within the size limit (a big episode alone)
        here = [e for e, loc in enumerate(locations) if rel == f"data/chunk-{loc[0]:03d}/file-{loc[1]:03d}.parquet"]
        pf = pq.ParquetFile(root / rel)
        for g in range(pf.metadata.num_row_groups):
            ep = pf.read_row_group(g, columns=["episode_index", "frame_index"])
            assert ep.column("frame_index")[0].as_py() == 0  # a row group starts with an episode's first frame
        assert pf.metadata.num_rows == sum(int(ds.meta.episodes[e]["length"]) for e in here)
        assert (root / rel).stat().st_size <= 0.04 * 1024 * 1024 or len(here) == 1
    assert sidecar.read_episodes(root) == records_before
    for e in range(10):  # ground truth follows its episode index
        assert np.array_equal(load_ground_truth(root, e)["contact"], truth_before[e])
    arrays = load_episodes(root, split=None)
    assert np.array_equal(arrays.state, arrays_before.state) and np.array_equal(arrays.tactile, arrays_before.tactile)
    assert np.array_equal(arrays.lengths, arrays_before.lengths)
    assert arrays.timing.keys() == arrays_before.timing.keys()
    report = check_dataset(root)
    assert report.ok, report.problems
    history = sidecar.read_dataset_info(root)["history"]
    assert history[-1]["command"] == "compact"
    assert not atomic.staging_path(root.resolve()).exists() and not atomic.journal_path(root.resolve()).exists()


def test_compact_twice_is_idempotent(tmp_path):
    root = _dataset(tmp_path)
    compact.compact_dataset(root, report=_quiet)
    inodes = {rel: (root / rel).stat().st_ino for rel in _files(root) + _files(root, "meta/episodes")}
    lines: list[str] = []
    again = compact.compact_dataset(root, report=lines.append)
    assert not again.changed and "already compact" in lines[0]
    assert {rel: (root / rel).stat().st_ino for rel in inodes} == inodes
    assert compact.plan_compaction(root).unchanged


def test_dry_run_and_the_cli(tmp_path, capsys):
    from tasa_data.datasets.cli import main

    root = _dataset(tmp_path, n=4)
    assert main(["compact", f"--root={root}", "--dry_run=true"]) == 0
    assert "dry run" in capsys.readouterr().out and len(_files(root)) == 4
    assert main(["compact", f"--root={root}"]) == 0
    assert "compacted" in capsys.readouterr().out and len(_files(root)) < 4
    assert main(["compact", f"--root={tmp_path / 'missing'}"]) == 2


ATOMIC_STEPS = ("built", "verified", "swapped", "cleaned")


class _Killed(BaseException):
    """Raised at a step of the compaction (nothing of the edit runs after it but its own clean-up)."""


@pytest.mark.parametrize("step", compact.STEPS + ATOMIC_STEPS)
def test_a_failure_at_each_step_leaves_the_old_or_the_new_dataset(tmp_path, monkeypatch, step):
    root = _dataset(tmp_path)
    before, old_files = _frames(root), _files(root)

    def hook(name: str) -> None:
        if name == step:
            raise _Killed(name)

    monkeypatch.setattr(atomic, "fault_hook", hook)
    with pytest.raises(_Killed):
        compact.compact_dataset(root, report=_quiet)
    monkeypatch.setattr(atomic, "fault_hook", None)
    landed = step in ("swapped", "cleaned")
    assert (_files(root) != old_files) == landed
    _same(before, _frames(root))  # every episode, old or new layout
    assert check_dataset(root).ok
    repair(root)
    assert not atomic.staging_path(root.resolve()).exists()
    assert check_dataset(root).ok
    compact.compact_dataset(root, report=_quiet)  # and the next compaction completes
    _same(before, _frames(root))


def test_a_failure_between_the_two_fallback_renames_is_rolled_forward(tmp_path, monkeypatch):
    root = _dataset(tmp_path)
    before = _frames(root)
    monkeypatch.setattr(atomic, "_renameat2_exchange", lambda a, b: False)

    def hook(name: str) -> None:
        if name == "moved-old-aside":
            raise _Killed(name)

    monkeypatch.setattr(atomic, "fault_hook", hook)
    with pytest.raises(_Killed):
        compact.compact_dataset(root, report=_quiet)
    _same(before, _frames(root))
    assert len(_files(root)) < 10  # the verified new layout was put in place


_CHILD = textwrap.dedent(
    """
    import os, signal, sys
    from tasa_data.datasets import atomic, compact

    def hook(name):
        if name == sys.argv[2]:
            os.kill(os.getpid(), signal.SIGKILL)

    atomic.fault_hook = hook
    compact.compact_dataset(sys.argv[1])
    """
)


@pytest.mark.parametrize("step", ["compact-data", "swapped"])
def test_a_sigkill_of_a_compacting_process_leaves_a_loadable_dataset(tmp_path, step):
    root = _dataset(tmp_path)
    before = _frames(root)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(root), step], env=env, capture_output=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    assert atomic.journal_path(root.resolve()).exists()  # the edit journal names the killed edit
    _same(before, _frames(root))  # loadable with every episode before anything is cleaned up
    with DatasetWriter(root, "pencil") as w:  # opening it finishes the interrupted edit
        assert w.num_episodes == 10
    assert not atomic.journal_path(root.resolve()).exists()
    assert not atomic.staging_path(root.resolve()).exists()
    assert (len(_files(root)) < 10) == (step == "swapped")
    assert check_dataset(root).ok
    _same(before, _frames(root))


def test_recording_resumes_on_a_compacted_dataset_with_new_files(tmp_path):
    root = _dataset(tmp_path)
    compact.compact_dataset(root, report=_quiet)
    compacted = _files(root)
    last = max(int(p.split("file-")[1][:3]) for p in compacted)
    extra = [Spec(PENCIL[0], source_id=50 + i, length=9) for i in range(3)]
    from dataset_factory import _record, episode_arrays

    from tasa_data.datasets.tasks import get_task

    with DatasetWriter(root, "pencil") as w:
        for i, spec in enumerate(extra):
            w.write_episode(
                {**episode_arrays(spec), "task": get_task("pencil").task_string(spec.condition)},
                _record("pencil", 10 + i, spec),
            )
    new = [p for p in _files(root) if p not in compacted]
    assert [int(p.split("file-")[1][:3]) for p in new] == [last + 1, last + 2, last + 3]  # own files again
    assert set(compacted) <= set(_files(root))
    report = check_dataset(root)
    assert report.ok, report.problems
    assert markers(root) == [*range(1, 11), 50, 51, 52]
    before = _frames(root)
    compact.compact_dataset(root, report=_quiet)  # the next compaction folds them in
    _same(before, _frames(root))
    assert markers(root) == [*range(1, 11), 50, 51, 52]
    assert check_dataset(root).ok


def test_merge_delete_relabel_resample_and_export_on_compacted_datasets(tmp_path):
    a, b = _dataset(tmp_path, "a", n=6), _dataset(tmp_path, "b", n=4)
    fast = tmp_path / "fast"
    make_dataset(fast, "pencil", _specs(5), fps=20, jitter_ns=3_000_000)
    _set_limits(fast)
    for root in (a, b, fast):
        compact.compact_dataset(root, report=_quiet)
        assert len(_files(root)) < len(sidecar.read_episodes(root))

    merged = tmp_path / "merged"
    merge.merge([a, b], merged, report=_quiet)
    assert markers(merged) == [*range(1, 7), *range(1, 5)]
    assert check_dataset(merged).ok

    curate.delete_episodes(a, curate.EpisodeQuery(episodes=[1, 4]), report=_quiet)
    assert markers(a) == [1, 3, 4, 6]
    assert [r.episode_index for r in sidecar.read_episodes(a)] == [0, 1, 2, 3]
    assert check_dataset(a).ok

    curate.relabel(a, curate.EpisodeQuery(episodes=[0]), condition={"angle": 20}, report=_quiet)
    assert sidecar.read_episodes(a)[0].condition["angle"] == 20
    assert check_dataset(a).ok, check_dataset(a).problems

    slow = tmp_path / "slow"
    resample.resample(fast, slow, fps=10, report=_quiet)
    assert load_stock(slow).fps == 10 and check_dataset(slow).ok
    assert markers(slow) == [1, 2, 3, 4, 5]

    npz = tmp_path / "b.npz"
    export_npz(b, npz)
    back = tmp_path / "back"
    import_npz(npz, back, report=_quiet)
    assert np.array_equal(load_episodes(back, split=None).state, load_episodes(b, split=None).state)


def test_camera_videos_are_concatenated_and_decode_the_same_frames(tmp_path):
    from test_record_camera import KEY, PENCIL, SPEC, camera_frames, decoded_counters, load

    from tasa_data.datasets.sidecar import EpisodeRecord

    root = tmp_path / "cam"
    with DatasetWriter(root, "pencil", cameras=[SPEC]) as w:
        for i in range(3):
            w.write_episode(camera_frames(5 + i, seed=i + 1), EpisodeRecord(0, "pencil", dict(PENCIL)))
    before = decoded_counters(load(root))
    assert len(list((root / "videos" / KEY).glob("*/*.mp4"))) == 3
    compact.compact_dataset(root, report=_quiet)
    assert len(list((root / "videos" / KEY).glob("*/*.mp4"))) == 1
    ds = load(root)
    assert decoded_counters(ds) == before
    froms = [float(e[f"videos/{KEY}/from_timestamp"]) for e in ds.meta.episodes]
    assert froms[0] == 0.0 and froms[1] > 0 and froms[2] > froms[1]
    report = check_dataset(root)
    assert report.ok, report.problems


def test_a_dataset_with_an_episode_waiting_in_the_journal_is_refused(tmp_path):
    root = _dataset(tmp_path, n=3)
    journal = root / sidecar.JOURNAL_DIR
    journal.mkdir(parents=True, exist_ok=True)
    (journal / "episode_000003.npz").write_bytes(b"")
    with pytest.raises(atomic.DatasetEditError, match="repair"):
        compact.compact_dataset(root, report=_quiet)
    assert len(_files(root)) == 3


def test_an_empty_dataset_has_nothing_to_compact(tmp_path):
    root = tmp_path / "empty"
    with DatasetWriter(root, "pencil"):
        pass
    lines: list[str] = []
    assert not compact.compact_dataset(root, report=lines.append).changed
    assert "nothing to compact" in lines[0]
