"""Batch writes (`DatasetWriter.write_episodes`): many finished episodes committed as groups, one data file and
one episodes-metadata file each, loaded by stock lerobot; the statistics equal lerobot's; the work of a write
does not grow with the episodes already in the dataset."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from test_writer_durability import PENCIL, episode_markers, load, make_frames

from tasa_data.datasets import sidecar
from tasa_data.datasets.batch import episodes_stats
from tasa_data.datasets.check import check_dataset
from tasa_data.datasets.sidecar import EpisodeRecord, load_ground_truth
from tasa_data.datasets.writer import DatasetWriter


def _items(seeds, lengths, task_string="insert a lead", gt=False):
    out = []
    for s, n in zip(seeds, lengths, strict=True):
        truth = {"self_force": np.full((n, 3), float(s), dtype=np.float32)} if gt else None
        out.append((make_frames(n, seed=s, task_string=task_string), EpisodeRecord(0, "pencil", dict(PENCIL)), truth))
    return out


def _files(root: Path, sub: str) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in (root / sub).glob("*/*.parquet"))


# ----- statistics


def _stats_cases(rng: np.random.Generator) -> list[dict[str, np.ndarray]]:
    cases = []
    for length in (1, 2, 3, 7, 50, 50, 50, 120):
        a = rng.normal(size=(length, 8)).astype(np.float32) * rng.choice([1e-6, 1.0, 1e4])
        a[:, 2] = 7.0  # a constant column
        a[:, 3] = 1000.0 + rng.normal(size=length).astype(np.float32) * 1e-5  # a range below float32 resolution
        b = np.round(rng.normal(scale=50, size=(length, 30)) / 40).astype(np.float32)  # many equal values
        cases.append(
            {
                "a": a,
                "b": b,
                "c": (10**12 + np.arange(length) * 10**8).astype(np.int64),
                "d": np.full(length, 3.5, np.float32),
                "e": rng.integers(-3, 3, size=(length, 3)),
            }
        )
    return cases


def test_episode_statistics_are_lerobots_value_for_value():
    from lerobot.datasets.compute_stats import compute_episode_stats

    features = {
        "a": {"dtype": "float32", "shape": (8,)},
        "b": {"dtype": "float32", "shape": (30,)},
        "c": {"dtype": "int64", "shape": (1,)},
        "d": {"dtype": "float32", "shape": (1,)},
        "e": {"dtype": "int64", "shape": (3,)},
    }
    cases = _stats_cases(np.random.default_rng(0))
    got = episodes_stats(cases, features)
    for buf, ours in zip(cases, got, strict=True):
        ref = compute_episode_stats(buf, features)
        assert set(ours) == set(ref)
        for key, stats in ref.items():
            assert set(ours[key]) == set(stats), key
            for name, value in stats.items():
                mine = ours[key][name]
                assert mine.shape == value.shape, (key, name)
                # the same floats, not approximately: the dataset's statistics do not depend on the writer
                assert np.array_equal(mine.astype(np.float64), value.astype(np.float64)), (len(buf["c"]), key, name)


# ----- groups


def test_a_batch_is_one_group_that_stock_lerobot_loads(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, "pencil") as w:
        w.write_episode(make_frames(6, seed=0), EpisodeRecord(0, "pencil", dict(PENCIL)))
        items = _items([1, 2, 3], [9, 4, 12], gt=True)
        items[1] = (make_frames(4, seed=2, task_string="a second task"), items[1][1], items[1][2])
        assert w.write_episodes(items) == [1, 2, 3]
        assert w.write_episode(make_frames(5, seed=4), EpisodeRecord(0, "pencil", dict(PENCIL))) == 4
    # one data file and one episodes-metadata file for the whole group, between the single episodes' own
    assert _files(root, "data") == [f"data/chunk-000/file-00{i}.parquet" for i in range(3)]
    assert _files(root, "meta/episodes") == [f"meta/episodes/chunk-000/file-00{i}.parquet" for i in range(3)]
    ds = load(root)
    assert (ds.num_episodes, ds.num_frames) == (5, 6 + 9 + 4 + 12 + 5)
    assert episode_markers(ds) == {0: [0], 1: [1], 2: [2], 3: [3], 4: [4]}
    assert ds.meta.tasks.index.tolist() == ["insert a lead", "a second task"]
    assert [int(ds[i]["task_index"]) for i in (0, 6 + 9, 6 + 9 + 4)] == [0, 1, 0]
    frame = ds[6 + 9 + 2]  # episode 2, frame 2
    assert (int(frame["episode_index"]), int(frame["frame_index"]), int(frame["index"])) == (2, 2, 17)
    assert float(frame["timestamp"]) == pytest.approx(0.2)
    assert [r.episode_index for r in sidecar.read_episodes(root)] == [0, 1, 2, 3, 4]
    assert [r.length for r in sidecar.read_episodes(root)] == [6, 9, 4, 12, 5]
    assert load_ground_truth(root, 3)["self_force"].tolist() == [[3.0] * 3] * 12
    info = json.loads((root / "meta" / "info.json").read_text())
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (5, 36, 2)
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert stats["observation.state"]["count"] == [36]
    assert stats["observation.state"]["max"][0] == 4004.0  # episode 4's last marker
    report = check_dataset(root)
    assert report.ok and not report.warnings, (report.problems, report.warnings)
    assert not list((root / sidecar.JOURNAL_DIR).iterdir())


def test_groups_follow_lerobots_file_size_limit(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, "pencil") as w:
        pass
    info_path = root / "meta" / "info.json"
    frame_bytes = (8 + 180 + 8) * 4 + 5 * 8 + 4 + 4 * 8  # the default hand's row, uncompressed
    info = json.loads(info_path.read_text())
    info["data_files_size_in_mb"] = 25 * frame_bytes / 2**20  # room for two 10-frame episodes, not three
    info_path.write_text(json.dumps(info, indent=4))
    with DatasetWriter(root, "pencil") as w:
        assert w.write_episodes(_items(range(5), [10] * 5)) == [0, 1, 2, 3, 4]
    assert len(_files(root, "data")) == 3  # groups of 2, 2 and 1
    ds = load(root)
    assert ds.num_episodes == 5 and episode_markers(ds) == {i: [i] for i in range(5)}
    assert ds.meta.episodes["data/file_index"] == [0, 0, 1, 1, 2]
    assert check_dataset(root).ok


def test_a_bad_episode_in_the_batch_writes_nothing(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, "pencil") as w:
        w.write_episodes(_items([0], [5]))
        items = _items([1, 2], [5, 5])
        items[1][0]["action"] = items[1][0]["action"][:3]  # frames of unequal length
        with pytest.raises(ValueError, match="action"):
            w.write_episodes(items)
        assert w.num_episodes == 1
    assert len(_files(root, "data")) == 1 and load(root).num_episodes == 1


# ----- the work of a write does not grow with the dataset


class _Reads:
    """Counts what a block reads from the dataset: parquet files opened, files opened, folders listed."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, root: Path) -> None:
        import builtins
        import io

        import pandas as pd
        import pyarrow.parquet as pq

        self.calls: list[str] = []
        prefix = str(root.resolve())

        def mine(path: object) -> bool:
            try:
                return str(Path(os.fsdecode(path)).resolve()).startswith(prefix)  # type: ignore[arg-type]
            except (TypeError, ValueError):
                return False

        def counting(name: str, real, reading=lambda *a, **k: True):
            def wrapper(*args, **kwargs):
                if args and mine(args[0]) and reading(*args, **kwargs):
                    self.calls.append(f"{name} {Path(os.fsdecode(args[0])).name}")
                return real(*args, **kwargs)

            return wrapper

        def read_mode(path, mode="r", *a, **k):
            return "r" in mode and "+" not in mode

        for mod, name in ((pq, "read_table"), (pq, "read_metadata"), (pq, "read_schema"), (pd, "read_parquet")):
            monkeypatch.setattr(mod, name, counting(name, getattr(mod, name)))
        monkeypatch.setattr(pq, "ParquetFile", counting("ParquetFile", pq.ParquetFile))
        monkeypatch.setattr(builtins, "open", counting("open", builtins.open, read_mode))
        monkeypatch.setattr(io, "open", counting("open", io.open, read_mode))  # Path.read_text, Path.open
        for name in ("listdir", "scandir"):
            monkeypatch.setattr(os, name, counting(name, getattr(os, name)))
        for name in ("glob", "rglob", "iterdir"):
            real = getattr(Path, name)
            monkeypatch.setattr(Path, name, counting(f"Path.{name}", real))


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {
        p.relative_to(root).as_posix(): (p.stat().st_mtime_ns, p.stat().st_size)
        for p in root.rglob("*")
        if p.is_file() and sidecar.QUARANTINE_DIR.as_posix() not in p.as_posix()
    }


def _write_work(root: Path, monkeypatch: pytest.MonkeyPatch, first_seed: int) -> tuple[list[str], set[str]]:
    """Reads and files written by one write_episodes of 20 episodes into the dataset at `root`."""
    import pyarrow.parquet as pq

    with DatasetWriter(root, "pencil") as w:
        before = _snapshot(root)
        n = w.num_episodes
        with monkeypatch.context() as m:
            reads = _Reads(m, root)
            w.write_episodes(_items(range(first_seed, first_seed + 20), [4] * 20, gt=True))
            calls = list(reads.calls)
            # the counter sees reads: the sidecar, a data file
            sidecar.read_episodes(root)
            pq.read_metadata(root / "data" / "chunk-000" / "file-000.parquet")
            assert reads.calls[len(calls) :] == ["open episodes.jsonl", "read_metadata file-000.parquet"]
        after = _snapshot(root)
    assert load(root).num_episodes == n + 20
    written = {p for p, v in after.items() if before.get(p) != v}
    return calls, written


def test_a_write_into_a_dataset_of_1000_episodes_does_the_work_of_a_write_into_a_small_one(tmp_path, monkeypatch):
    big, small = tmp_path / "big", tmp_path / "small"
    with DatasetWriter(big, "pencil") as w:  # 1,000 episodes, as 10 groups of 100
        for g in range(10):
            w.write_episodes(_items(range(100 * g, 100 * g + 100), [3] * 100, gt=True))
    with DatasetWriter(small, "pencil") as w:
        w.write_episodes(_items(range(10), [3] * 10, gt=True))
    assert load(big).num_episodes == 1000

    reads_big, written_big = _write_work(big, monkeypatch, 5000)
    reads_small, written_small = _write_work(small, monkeypatch, 5000)
    # Nothing of the dataset is read back while writing: not the episodes metadata, the data, the sidecar.
    assert reads_big == reads_small == []

    def kinds(written: set[str]) -> dict[str, int]:
        out: dict[str, int] = {}
        for p in written:
            kind = "ground truth" if p.startswith(sidecar.GROUND_TRUTH_DIR.as_posix()) else p.rsplit("/", 1)[0]
            out[kind] = out.get(kind, 0) + 1
        return out

    # The same files written either way: the group's data file and episodes-metadata file, info.json,
    # stats.json, the sidecar and the group's 20 ground-truth files; nothing of the episodes already there.
    assert (
        kinds(written_big)
        == kinds(written_small)
        == {
            "data/chunk-000": 1,
            "meta/episodes/chunk-000": 1,
            "meta": 2,
            "meta/tasa": 1,
            "ground truth": 20,
        }
    )
    assert {p.rsplit("/", 1)[1] for p in written_big if p.startswith("meta/") and p.count("/") == 1} == {
        "info.json",
        "stats.json",
    }
    assert "data/chunk-000/file-010.parquet" in written_big and "data/chunk-000/file-001.parquet" in written_small
    assert [r.episode_index for r in sidecar.read_episodes(big)] == list(range(1020))
