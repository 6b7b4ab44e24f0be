"""select / filter, delete-episodes and relabel on generated datasets, each result loaded with stock LeRobotDataset."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest
from dataset_factory import Spec, load_stock, make_dataset, markers

from tasa_data.datasets import curate, sidecar
from tasa_data.datasets.atomic import DatasetEditError
from tasa_data.datasets.export import read_frames
from tasa_data.datasets.sidecar import load_ground_truth
from tasa_data.datasets.tasks import get_task
from tasa_data.hand import DEFAULT_PROFILE

PENCIL = get_task("pencil")
SPECS = [
    Spec({"diameter": 0.7, "angle": -20}, source_id=1, outcome="success", recorded_at="2025-06-01T10:00:00+00:00"),
    Spec({"diameter": 0.9, "angle": 0}, source_id=2, outcome="failure", recorded_at="2025-06-02T10:00:00+00:00"),
    Spec({"diameter": 2.0, "angle": 20}, source_id=3, outcome="success", recorded_at="2025-06-03T10:00:00+00:00"),
    Spec({"diameter": 0.7, "angle": 0}, source_id=4, rig="real", recorded_at="2025-06-04T10:00:00+00:00"),
]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("curate") / "pencil"
    written = make_dataset(root, "pencil", SPECS, ground_truth=True)
    return root, written


@pytest.fixture
def ds(base, tmp_path) -> tuple[Path, dict]:
    root = tmp_path / "pencil"
    shutil.copytree(base[0], root)
    return root, base[1]


def _quiet(_: str) -> None:
    pass


def _tree_digest(root: Path, sub: str) -> str:
    h = hashlib.sha256()
    for p in sorted((root / sub).rglob("*")):
        if p.is_file():
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def _frames_equal(root: Path, written: dict, source_episodes: list[int]) -> None:
    eps = read_frames(root)
    assert [e.episode_index for e in eps] == list(range(len(source_episodes)))
    for e, src in zip(eps, source_episodes):
        for key, arr in written[src].items():
            np.testing.assert_array_equal(e.arrays[key], arr, err_msg=f"{key} of source episode {src}")


@pytest.mark.parametrize("command", ["select", "filter"])
def test_select_by_condition_makes_a_renumbered_dataset_and_leaves_the_source(ds, tmp_path, command):
    root, written = ds
    before = _tree_digest(root, "data")
    out = tmp_path / "thin"
    from tasa_data.datasets.manage_cli import main

    assert main([command, f"--root={root}", f"--output_root={out}", "--condition.diameter=0.7"]) == 0
    assert markers(out) == [1, 4]
    recs = sidecar.read_episodes(out)
    assert [(r.episode_index, r.condition, r.extra["source_id"]) for r in recs] == [
        (0, {"diameter": 0.7, "angle": -20}, 1),
        (1, {"diameter": 0.7, "angle": 0}, 4),
    ]
    assert recs[1].rig == "real" and recs[0].baseline == [1.0] * DEFAULT_PROFILE.n_tactile
    _frames_equal(out, written, [0, 3])
    # the ground truth follows its episode
    np.testing.assert_array_equal(load_ground_truth(out, 1)["contact"], load_ground_truth(root, 3)["contact"])
    assert _tree_digest(root, "data") == before
    assert load_stock(root).meta.total_episodes == len(SPECS)


def test_select_by_outcome_split_rig_date_and_list(ds, tmp_path):
    root, _ = ds
    Q = curate.EpisodeQuery

    def chosen(q):
        return curate.select(root, tmp_path / "x", q, dry_run=True, report=_quiet).chosen

    assert chosen(Q(outcome="success")) == [0, 2]
    assert chosen(Q(split="test")) == [1]  # 0.9 mm is a test diameter
    assert chosen(Q(rig="real")) == [3]
    assert chosen(Q(since="2025-06-02", until="2025-06-04")) == [1, 2]
    assert chosen(Q(episodes=[3, 1])) == [1, 3]
    assert chosen(Q(condition={"angle": "0"}, outcome="failure")) == [1]
    assert not (tmp_path / "x").exists()  # dry runs write nothing


def test_select_refuses_no_match_existing_output_and_bad_values(ds, tmp_path):
    root, _ = ds
    with pytest.raises(DatasetEditError, match="no episode"):
        curate.select(root, tmp_path / "x", curate.EpisodeQuery(condition={"diameter": 1.4}), report=_quiet)
    with pytest.raises(DatasetEditError, match="already exists"):
        curate.select(root, root, curate.EpisodeQuery(outcome="success"), report=_quiet)
    with pytest.raises(DatasetEditError, match="valid values"):
        curate.select(root, tmp_path / "x", curate.EpisodeQuery(condition={"diameter": 3.3}), report=_quiet)
    with pytest.raises(DatasetEditError, match="outcome"):
        curate.select(root, tmp_path / "x", curate.EpisodeQuery(outcome="great"), report=_quiet)
    assert not (tmp_path / "x").exists()


def test_delete_episodes_in_place_renumbers_frames_sidecar_and_ground_truth(ds):
    root, written = ds
    gt3 = load_ground_truth(root, 3)["contact"]
    result = curate.delete_episodes(root, curate.EpisodeQuery(outcome="failure"), report=_quiet)
    assert result.chosen == [1] and result.episodes_after == 3
    assert markers(root) == [1, 3, 4]
    recs = sidecar.read_episodes(root)
    assert [r.extra["source_id"] for r in recs] == [1, 3, 4]
    assert [r.episode_index for r in recs] == [0, 1, 2]
    _frames_equal(root, written, [0, 2, 3])
    np.testing.assert_array_equal(load_ground_truth(root, 2)["contact"], gt3)
    assert not load_ground_truth(root, 3)
    assert sidecar.read_dataset_info(root)["history"][-1]["command"] == "delete-episodes"
    assert sorted(p.name for p in root.parent.iterdir()) == ["pencil"]  # no staging or journal left


def test_delete_dry_run_and_refusals(ds):
    root, _ = ds
    before = _tree_digest(root, ".")
    lines: list[str] = []
    curate.delete_episodes(root, curate.EpisodeQuery(episodes=[0, 2]), dry_run=True, report=lines.append)
    assert "deleting 2 [0, 2], keeping 2 episodes (40 frames)" in lines[0]
    assert _tree_digest(root, ".") == before
    with pytest.raises(DatasetEditError, match="needs a choice"):
        curate.delete_episodes(root, curate.EpisodeQuery(), report=_quiet)
    with pytest.raises(DatasetEditError, match="every episode"):
        curate.delete_episodes(root, curate.EpisodeQuery(episodes=[0, 1, 2, 3]), report=_quiet)
    with pytest.raises(DatasetEditError, match="do not exist"):
        curate.delete_episodes(root, curate.EpisodeQuery(episodes=[9]), report=_quiet)
    assert _tree_digest(root, ".") == before


def test_relabel_outcome_and_split_touches_only_the_sidecar(ds):
    root, _ = ds
    data_before = _tree_digest(root, "data")
    curate.relabel(root, curate.EpisodeQuery(episodes=[3]), outcome="failure", split="test", report=_quiet)
    recs = sidecar.read_episodes(root)
    assert (recs[3].outcome, recs[3].split) == ("failure", "test")
    assert [(r.outcome, r.split) for r in recs[:3]] == [("success", "train"), ("failure", "test"), ("success", "train")]
    assert _tree_digest(root, "data") == data_before
    assert load_stock(root).meta.total_episodes == len(SPECS)


def test_relabel_condition_changes_task_string_and_split_not_the_frames(ds):
    root, written = ds
    curate.relabel(root, curate.EpisodeQuery(episodes=[0]), condition={"angle": 10}, report=_quiet)
    rec = sidecar.read_episodes(root)[0]
    assert rec.condition == {"diameter": 0.7, "angle": 10}
    assert rec.split == "test"  # -10/+10 deg are test angles in the paper
    stock = load_stock(root)
    assert stock[0]["task"] == PENCIL.task_string({"diameter": 0.7, "angle": 10})
    assert stock[int(stock.meta.episodes[2]["dataset_from_index"])]["task"] == PENCIL.task_string(SPECS[2].condition)
    _frames_equal(root, written, [0, 1, 2, 3])


def test_relabel_refuses_bad_labels(ds):
    root, _ = ds
    with pytest.raises(DatasetEditError, match="set_outcome"):
        curate.relabel(root, curate.EpisodeQuery(episodes=[0]), outcome="meh", report=_quiet)
    with pytest.raises(DatasetEditError, match="valid values"):
        curate.relabel(root, curate.EpisodeQuery(episodes=[0]), condition={"angle": 15}, report=_quiet)
    with pytest.raises(DatasetEditError, match="needs --set"):
        curate.relabel(root, curate.EpisodeQuery(episodes=[0]), report=_quiet)


def test_cli_one_line_errors_and_dry_run(ds, tmp_path, capsys):
    from tasa_data.datasets.manage_cli import main

    root, _ = ds
    assert main(["delete-episodes", f"--root={root}", "--episodes=[1]", "--dry_run=true"]) == 0
    assert "deleting 1 [1]" in capsys.readouterr().out
    assert load_stock(root).meta.total_episodes == len(SPECS)
    assert main(["relabel", f"--root={root}", "--episodes=[0]", "--set_outcome=meh"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]  # lerobot may log its video-decoder warning first
    assert err.startswith("tasa-dataset relabel: error:") and "expected one of success" in err
    assert main(["select", f"--root={tmp_path / 'nope'}", f"--output_root={tmp_path / 'o'}"]) == 2
    assert "no meta/info.json" in capsys.readouterr().err
