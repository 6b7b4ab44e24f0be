"""merge (renumbering, sidecars, refusals) and resample (zero-order hold on the recorded ticks)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from dataset_factory import Spec, load_stock, make_dataset, markers

from tasa_data.datasets import merge, resample, sidecar
from tasa_data.datasets.atomic import DatasetEditError
from tasa_data.datasets.export import read_frames
from tasa_data.datasets.sidecar import load_ground_truth
from tasa_data.hand import FOUR_FINGER_PROFILE

CLIP = [{"size": "small", "position": p} for p in ("front", "middle", "back")]


def _quiet(_: str) -> None:
    pass


@pytest.fixture(scope="module")
def sets(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("merge")
    out = {"a": base / "a", "b": base / "b", "fast": base / "fast"}
    make_dataset(out["a"], "clip", [Spec(CLIP[0], source_id=1), Spec(CLIP[1], source_id=2, outcome="failure")])
    make_dataset(out["b"], "clip", [Spec(CLIP[2], source_id=3, outcome="success")], ground_truth=True)
    make_dataset(out["fast"], "clip", [Spec(CLIP[0], source_id=5, length=41)], fps=20, jitter_ns=4_000_000)
    return out


def test_merge_renumbers_episodes_and_joins_sidecars(sets, tmp_path):
    out = tmp_path / "clip"
    from tasa_data.datasets.manage_cli import main

    assert main(["merge", f"--inputs=[{sets['a']},{sets['b']}]", f"--output_root={out}"]) == 0
    assert markers(out) == [1, 2, 3]
    recs = sidecar.read_episodes(out)
    assert [(r.episode_index, r.condition["position"], r.outcome) for r in recs] == [
        (0, "front", "unlabelled"),
        (1, "middle", "failure"),
        (2, "back", "success"),
    ]
    assert load_stock(out).meta.total_frames == 60
    np.testing.assert_array_equal(load_ground_truth(out, 2)["contact"], load_ground_truth(sets["b"], 0)["contact"])
    history = sidecar.read_dataset_info(out)["history"][-1]
    assert history["command"] == "merge" and [s["episodes"] for s in history["sources"]] == [2, 1]


def test_merge_dry_run_writes_nothing(sets, tmp_path):
    lines: list[str] = []
    merge.merge([sets["a"], sets["b"]], tmp_path / "m", dry_run=True, report=lines.append)
    assert "3 episodes, 60 frames" in lines[1] and not (tmp_path / "m").exists()


def test_merge_refuses_different_fps_task_profile_and_features(sets, tmp_path):
    with pytest.raises(DatasetEditError, match="20 fps.*resample"):
        merge.merge([sets["a"], sets["fast"]], tmp_path / "m", report=_quiet)
    other_task = tmp_path / "coin"
    make_dataset(other_task, "coin", [Spec({"coin": "1yen", "slot": "left"}, length=5)])
    with pytest.raises(DatasetEditError, match="task 'coin'.*one dataset per task"):
        merge.merge([sets["a"], other_task], tmp_path / "m", report=_quiet)
    four = tmp_path / "four"
    make_dataset(four, "clip", [Spec(CLIP[0], length=5)], profile=FOUR_FINGER_PROFILE)
    with pytest.raises(DatasetEditError, match="hand profile.*active_fingers"):
        merge.merge([sets["a"], four], tmp_path / "m", report=_quiet)
    # Same profile in the sidecar, other features on disk (e.g. an older format): named, refused.
    odd = tmp_path / "odd"
    shutil.copytree(sets["b"], odd)
    info_path = odd / "meta" / "info.json"
    info_path.write_text(info_path.read_text().replace('"timing.leader_ns"', '"timing.leader2_ns"'))
    with pytest.raises(DatasetEditError, match="different features.*timing.leader_ns"):
        merge.merge([sets["a"], odd], tmp_path / "m", report=_quiet)
    assert not (tmp_path / "m").exists()
    with pytest.raises(DatasetEditError, match="at least two"):
        merge.merge([sets["a"]], tmp_path / "m", report=_quiet)


def test_pick_frames_zero_order_hold():
    ms = 1_000_000
    ticks = np.array([0, 50, 101, 150, 199, 300, 352]) * ms  # jitter, and a gap after 199 ms
    picked = resample.pick_frames(ticks, fps=10)
    np.testing.assert_array_equal(picked.ticks_ns, np.array([0, 100, 200, 300]) * ms)
    # 101 ms is within a quarter period of the 100 ms tick; 199 is the latest before 200; 300 on time
    np.testing.assert_array_equal(picked.source_rows, [0, 2, 4, 5])
    assert picked.repeats == 0
    gap = resample.pick_frames(np.array([0, 50, 400]) * ms, fps=10)
    np.testing.assert_array_equal(gap.source_rows, [0, 1, 1, 1, 2])
    assert gap.repeats == 2 and gap.max_hold_ms == pytest.approx(250.0)
    with pytest.raises(DatasetEditError, match="backwards"):
        resample.pick_frames(np.array([0, 50, 40]) * ms, fps=10)


def test_resample_20hz_to_10hz_keeps_measured_frames(sets, tmp_path):
    src = sets["fast"]
    out = tmp_path / "slow"
    resample.resample(src, out, fps=10, report=_quiet)
    ds = load_stock(out)
    assert ds.meta.fps == 10 and ds.meta.total_episodes == 1
    source = read_frames(src)[0]
    result = read_frames(out)[0]
    assert result.length == 21  # 41 frames over 2.0 s at 20 Hz -> ticks at 0, 0.1, ..., 2.0 s
    ticks = source.arrays["timing.tick_ns"][:, 0]
    rows = resample.pick_frames(ticks, 10).source_rows
    for key in ("observation.state", "observation.tactile", "action", "timing.tactile_ns"):
        np.testing.assert_array_equal(result.arrays[key], source.arrays[key][rows])  # measured values, not blends
    t = result.arrays["timing.tick_ns"][:, 0]
    np.testing.assert_array_equal(np.diff(t), np.full(20, 100_000_000))
    rec = sidecar.read_episodes(out)[0]
    assert rec.length == 21 and rec.extra["resampled"]["from_fps"] == 20 and rec.condition == CLIP[0]
    assert sidecar.read_dataset_info(out)["fps"] == 10


def test_resample_refuses_upsampling_and_dry_run_writes_nothing(sets, tmp_path):
    with pytest.raises(DatasetEditError, match="only lowers"):
        resample.resample(sets["a"], tmp_path / "x", fps=20, report=_quiet)
    lines: list[str] = []
    resample.resample(sets["fast"], tmp_path / "x", fps=10, dry_run=True, report=lines.append)
    assert "21 frames" in lines[0] and not (tmp_path / "x").exists()
