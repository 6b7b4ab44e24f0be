"""The sidecar survives stock tools: lerobot's own delete_episodes / merge strip meta/tasa; `adopt` rebuilds it
(with and without the original sidecar), check names adopt when it is missing, and export -> import keeps the
ground truth."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from dataset_factory import Spec, make_dataset, markers

from tasa_data.datasets import sidecar
from tasa_data.datasets.adopt import UNRECOVERED, adopt
from tasa_data.datasets.atomic import DatasetEditError
from tasa_data.datasets.check import check_dataset, format_report
from tasa_data.datasets.cli import main
from tasa_data.datasets.export import read_frames

SPECS = {
    "pencil": [
        Spec({"diameter": 0.7, "angle": -20}, source_id=1, outcome="success", length=6),
        Spec({"diameter": 0.9, "angle": 0}, source_id=2, outcome="failure", length=7),
        Spec({"diameter": 2.0, "angle": 20}, source_id=3, outcome="success", split="test", length=6),  # relabelled
        Spec({"diameter": 0.7, "angle": 0}, source_id=4, rig="real", length=8),
    ],
    "self_touch": [Spec(source_id=i + 1, length=5, outcome=("success", "failure")[i % 2]) for i in range(11)],
}


def _quiet(_: str) -> None:
    pass


@pytest.fixture(scope="module")
def bases(tmp_path_factory) -> dict[str, Path]:
    out = {}
    for task, specs in SPECS.items():
        root = tmp_path_factory.mktemp(f"adopt_{task}") / task
        make_dataset(root, task, specs, ground_truth=True)
        out[task] = root
    return out


def _stock_delete(src: Path, out: Path, drop: list[int]) -> None:
    """What `lerobot-edit-dataset --operation.type=delete_episodes` does, in-process on local roots."""
    from lerobot.datasets.dataset_tools import delete_episodes
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    delete_episodes(LeRobotDataset("local/src", root=src), drop, output_dir=out, repo_id="local/out")


def _records_by_source(root: Path) -> dict[int, sidecar.EpisodeRecord]:
    return {int(r.extra["source_id"]): r for r in sidecar.read_episodes(root)}


def _ground_truth_follows(root: Path) -> int:
    """Each episode with ground truth: it equals the factory's (marker parity per frame). Returns how many."""
    n = 0
    for e in read_frames(root):
        gt = sidecar.load_ground_truth(root, e.episode_index)
        if gt:
            np.testing.assert_array_equal(gt["contact"], e.arrays["observation.state"][:, 0].astype(int) % 2)
            n += 1
    return n


@pytest.mark.parametrize("task", sorted(SPECS))
def test_stock_delete_strips_the_sidecar_and_check_names_adopt(bases, tmp_path, task, capsys):
    out = tmp_path / "out"
    _stock_delete(bases[task], out, [0])
    assert not (out / "meta" / "tasa").exists(), "lerobot now keeps meta/tasa: update docs/lerobot.md"
    report = check_dataset(out)
    assert not report.ok
    assert any("no sidecar" in p and f"tasa-dataset adopt --root {out}" in p for p in report.problems), report.problems
    assert len(report.problems) == 1, report.problems


@pytest.mark.parametrize("task", sorted(SPECS))
def test_adopt_with_the_original_sidecar_recovers_records_and_ground_truth(bases, tmp_path, task, capsys):
    src = tmp_path / "src"
    shutil.copytree(bases[task], src)
    out = tmp_path / "out"
    drop = [0, 2]
    _stock_delete(src, out, drop)
    original = _records_by_source(src)
    assert main(["adopt", f"--root={out}", f"--from_sidecar={src}"]) == 0
    assert "matched: " in capsys.readouterr().out
    report = check_dataset(out)
    assert report.ok, format_report(report)
    assert not any("adopted" in w for w in report.warnings)
    after = sidecar.read_episodes(out)
    assert [int(r.extra["source_id"]) for r in after] == markers(out)
    for r in after:
        before = original[int(r.extra["source_id"])]
        assert (r.split, r.outcome, r.rig, r.condition, r.baseline, r.recorded_at) == (
            before.split,
            before.outcome,
            before.rig,
            before.condition,
            before.baseline,
            before.recorded_at,
        )
        assert r.extra["adopted"]["matched"] == "content"
        assert r.extra["adopted"]["source_episode"] == before.episode_index
    assert _ground_truth_follows(out) == len(after)
    dinfo = sidecar.read_dataset_info(out)
    assert dinfo["task"] == task and dinfo["history"][-1]["command"] == "adopt"


def test_adopt_from_a_meta_tasa_folder_matches_by_task_string_and_length(bases, tmp_path):
    """Only the original's meta/tasa kept (its frames gone): unique (condition, length) pairs still match."""
    src = tmp_path / "src"
    shutil.copytree(bases["pencil"], src)
    out = tmp_path / "out"
    _stock_delete(src, out, [1])
    kept = tmp_path / "kept_meta" / "meta" / "tasa"
    shutil.copytree(src / "meta" / "tasa", kept)
    shutil.rmtree(src)
    adopt(out, [kept], report=_quiet)
    assert check_dataset(out).ok
    recs = sidecar.read_episodes(out)
    assert [r.extra["source_id"] for r in recs] == [1, 3, 4]
    assert all(r.extra["adopted"]["matched"] == "task string and length" for r in recs)
    assert recs[1].split == "test"  # the relabelled split came back
    assert _ground_truth_follows(out) == 3


@pytest.mark.parametrize("task", sorted(SPECS))
def test_adopt_without_the_sidecar_marks_what_it_could_not_recover(bases, tmp_path, task, capsys):
    out = tmp_path / "out"
    _stock_delete(bases[task], out, [1])
    lines: list[str] = []
    result = adopt(out, report=lines.append)
    assert result.unmatched == list(range(len(SPECS[task]) - 1))
    assert any("not recovered" in line and "--from_sidecar" in line for line in lines)
    report = check_dataset(out)
    assert report.ok, format_report(report)
    assert any("adopted without all their labels" in w for w in report.warnings), report.warnings
    recs = sidecar.read_episodes(out)
    survivors = [s for i, s in enumerate(SPECS[task]) if i != 1]
    for r, spec in zip(recs, survivors):
        assert r.condition == spec.condition and r.length == spec.length
        assert r.outcome == "unlabelled" and r.extra["adopted"]["unrecovered"] == UNRECOVERED
    # an adopted dataset is a toolkit dataset again: the toolkit's edits work on it
    assert main(["relabel", f"--root={out}", "--episodes=[0]", "--set_outcome=success"]) == 0
    assert check_dataset(out).ok


def test_adopt_after_a_stock_merge_with_both_sidecars(bases, tmp_path):
    from lerobot.datasets.dataset_tools import merge_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(bases["pencil"], a)
    make_dataset(b, "pencil", [Spec({"diameter": 1.3, "angle": 0}, source_id=7, outcome="success", length=9)])
    out = tmp_path / "merged"
    merge_datasets(
        [LeRobotDataset("local/a", root=a), LeRobotDataset("local/b", root=b)], output_repo_id="local/m", output_dir=out
    )
    assert not (out / "meta" / "tasa").exists()
    assert main(["adopt", f"--root={out}", f"--from_sidecar=[{a},{b}]"]) == 0
    assert check_dataset(out).ok
    assert [r.extra["source_id"] for r in sidecar.read_episodes(out)] == markers(out) == [1, 2, 3, 4, 7]
    assert _ground_truth_follows(out) == 4  # b was made without ground truth


def test_adopt_refusals(bases, tmp_path, capsys):
    with pytest.raises(DatasetEditError, match="already has a sidecar"):
        adopt(bases["pencil"], report=_quiet)
    out = tmp_path / "out"
    _stock_delete(bases["pencil"], out, [0])
    capsys.readouterr()
    assert main(["adopt", f"--root={out}", f"--from_sidecar={tmp_path / 'nowhere'}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--from_sidecar" in err[0] and "no meta/tasa/episodes.jsonl" in err[0]
    assert main(["adopt", f"--root={out}", "--dry_run=true"]) == 0
    assert not sidecar.episodes_path(out).exists()


def test_export_import_keeps_the_ground_truth(bases, tmp_path, capsys):
    npz, back = tmp_path / "x.npz", tmp_path / "back"
    assert main(["export", f"--root={bases['pencil']}", f"--output={npz}", "--split=train"]) == 0
    assert "ground_truth" not in capsys.readouterr().out  # not listed array by array
    assert main(["import", f"--source={npz}", f"--output_root={back}"]) == 0
    recs = sidecar.read_episodes(back)
    assert [r.extra["source_id"] for r in recs] == [1, 4]
    assert _ground_truth_follows(back) == 2
    assert check_dataset(back).ok
