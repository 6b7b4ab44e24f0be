"""Every `tasa-dataset` edit, on self-touch and on an object task, then `check`: it passes, and each surviving
episode keeps the split it had (the sidecar's split is the truth; the catalogue's is only compared).

The datasets are the factory's (a handful of short episodes at 20 fps, so that resample has a rate to lower);
each episode's `extra.source_id` (and its frame marker) says which original episode it is after renumbering.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from dataset_factory import Spec, make_dataset, markers

from tasa_data.datasets import sidecar
from tasa_data.datasets.check import check_dataset, format_report
from tasa_data.datasets.cli import main
from tasa_data.datasets.export import read_frames
from tasa_data.datasets.sidecar import load_ground_truth

FPS = 20
SELF_TOUCH = [Spec(source_id=i + 1, length=6, outcome=("success", "failure")[i % 2]) for i in range(12)]
PENCIL = [
    Spec({"diameter": 0.7, "angle": -20}, source_id=1, outcome="success"),
    Spec({"diameter": 0.9, "angle": 0}, source_id=2, outcome="failure"),  # a test condition
    Spec({"diameter": 2.0, "angle": 20}, source_id=3, outcome="success", split="test"),  # relabelled: off catalogue
    Spec({"diameter": 0.7, "angle": 0}, source_id=4),
    Spec({"diameter": 1.3, "angle": -20}, source_id=5, outcome="success"),
]
for _s in PENCIL:
    _s.length = 6
BASES = {"self_touch": SELF_TOUCH, "pencil": PENCIL}


@pytest.fixture(scope="module")
def bases(tmp_path_factory) -> dict[str, Path]:
    out = {}
    for task, specs in BASES.items():
        root = tmp_path_factory.mktemp(f"edit_check_{task}") / task
        make_dataset(root, task, specs, fps=FPS, ground_truth=True)
        out[task] = root
    return out


def _splits(root: Path) -> dict[int, str]:
    """source id -> recorded split."""
    return {int(r.extra["source_id"]): r.split for r in sidecar.read_episodes(root)}


def _cli(*argv: str) -> None:
    rc = main(list(argv))
    assert rc == 0, f"tasa-dataset {' '.join(argv)} exited {rc}"


def _relabel_split(root: Path, tmp: Path) -> Path:
    _cli("relabel", f"--root={root}", "--episodes=[1]", "--set_split=test")
    return root


def _relabel_split_train(root: Path, tmp: Path) -> Path:
    _cli("relabel", f"--root={root}", "--split=test", "--set_split=train")
    return root


def _relabel_outcome(root: Path, tmp: Path) -> Path:
    _cli("relabel", f"--root={root}", "--episodes=[0,2]", "--set_outcome=unlabelled")
    return root


def _delete(root: Path, tmp: Path) -> Path:
    _cli("delete-episodes", f"--root={root}", "--episodes=[0,3]")
    return root


def _delete_by_outcome(root: Path, tmp: Path) -> Path:
    _cli("delete-episodes", f"--root={root}", "--outcome=failure")
    return root


def _select(root: Path, tmp: Path) -> Path:
    out = tmp / "selected"
    _cli("select", f"--root={root}", f"--output_root={out}", "--episodes=[1,2,4]")
    return out


def _filter_split(root: Path, tmp: Path) -> Path:
    out = tmp / "filtered"
    _cli("filter", f"--root={root}", f"--output_root={out}", "--split=test")
    return out


def _merge(root: Path, tmp: Path) -> Path:
    other = tmp / "other"
    shutil.copytree(root, other)
    _cli("delete-episodes", f"--root={other}", "--episodes=[0]")
    out = tmp / "merged"
    _cli("merge", f"--inputs=[{other},{root}]", f"--output_root={out}")
    return out


def _resample(root: Path, tmp: Path) -> Path:
    out = tmp / "resampled"
    _cli("resample", f"--root={root}", f"--output_root={out}", "--fps=10")
    return out


def _export_import(root: Path, tmp: Path) -> Path:
    npz, out = tmp / "x.npz", tmp / "imported"
    _cli("export", f"--root={root}", f"--output={npz}")
    _cli("import", f"--source={npz}", f"--output_root={out}")
    return out


def _export_test_split_import(root: Path, tmp: Path) -> Path:
    npz, out = tmp / "x.npz", tmp / "imported"
    _cli("export", f"--root={root}", f"--output={npz}", "--split=test")
    _cli("import", f"--source={npz}", f"--output_root={out}")
    return out


def _relabel_then_delete_then_select(root: Path, tmp: Path) -> Path:
    _cli("relabel", f"--root={root}", "--episodes=[2]", "--set_split=test")
    _cli("delete-episodes", f"--root={root}", "--episodes=[0]")
    out = tmp / "chain"
    _cli("select", f"--root={root}", f"--output_root={out}", "--split=test")
    return out


EDITS: dict[str, Callable[[Path, Path], Path]] = {
    "relabel-split": _relabel_split,
    "relabel-split-train": _relabel_split_train,
    "relabel-outcome": _relabel_outcome,
    "delete-episodes": _delete,
    "delete-by-outcome": _delete_by_outcome,
    "select": _select,
    "filter-split": _filter_split,
    "merge": _merge,
    "resample": _resample,
    "export-import": _export_import,
    "export-split-import": _export_test_split_import,
    "relabel-delete-select": _relabel_then_delete_then_select,
}


@pytest.mark.parametrize("task", sorted(BASES))
@pytest.mark.parametrize("edit", sorted(EDITS))
def test_edit_then_check_passes_and_keeps_each_split(bases, tmp_path, task, edit, capsys):
    root = tmp_path / task
    shutil.copytree(bases[task], root)
    before = _splits(root)
    assert check_dataset(root).ok, format_report(check_dataset(root))
    result = EDITS[edit](root, tmp_path)
    capsys.readouterr()
    # what the edit itself changed on purpose
    expected = dict(before)
    if edit == "relabel-split":
        expected[2] = "test"  # episode 1 is source id 2
    elif edit == "relabel-split-train":
        expected = dict.fromkeys(before, "train")
    elif edit == "relabel-delete-select":
        expected[3] = "test"
    after = _splits(result)
    assert after, "the result has no sidecar"
    for source_id, split in after.items():
        assert split == expected[source_id], f"source {source_id}: split {split}, it had {expected[source_id]}"
    assert sorted(after) == sorted(set(markers(result))), "sidecar records do not follow their frames"
    # the ground truth follows its episode (the factory's is the frame marker's parity, frame by frame)
    for e in read_frames(result):
        gt = load_ground_truth(result, e.episode_index)
        assert "contact" in gt, f"{edit}: episode {e.episode_index} lost its ground truth"
        np.testing.assert_array_equal(gt["contact"], e.arrays["observation.state"][:, 0].astype(int) % 2)
    report = check_dataset(result)
    assert report.ok, format_report(report)
    assert main(["check", f"--root={result}"]) == 0
    out = capsys.readouterr().out
    assert "OK" in out.splitlines()[0]


def test_self_touch_split_is_not_recomputed_from_new_indices(bases, tmp_path):
    """The old failure: deleting episode 0 moves the held-out 10th episode to index 8; check recomputed it."""
    root = tmp_path / "st"
    shutil.copytree(bases["self_touch"], root)
    assert _splits(root)[10] == "test"
    _cli("delete-episodes", f"--root={root}", "--episodes=[0]")
    records = sidecar.read_episodes(root)
    assert records[8].split == "test" and records[8].extra["source_id"] == 10
    report = check_dataset(root)
    assert report.ok and not any("split" in w for w in report.warnings), format_report(report)


def test_off_catalogue_split_is_a_warning_not_a_failure(bases, tmp_path):
    root = tmp_path / "pencil"
    shutil.copytree(bases["pencil"], root)
    _cli("relabel", f"--root={root}", "--episodes=[0]", "--set_split=test")
    report = check_dataset(root)
    assert report.ok, format_report(report)
    (warning,) = [w for w in report.warnings if "split" in w]
    assert "[0, 2]" in warning and "catalogue" in warning
