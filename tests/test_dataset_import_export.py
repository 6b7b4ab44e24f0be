"""import (the lab's per-step pickles; an exported .npz) and export ([N, T, D] .npz): the round trip compared."""

from __future__ import annotations

import json
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
from dataset_factory import Spec, load_stock, make_dataset

from tasa_data.datasets import export, import_pickle, sidecar
from tasa_data.datasets.atomic import DatasetEditError
from tasa_data.datasets.tasks import get_task
from tasa_data.hand import DEFAULT_PROFILE, N_ALLEGRO_JOINTS

P = DEFAULT_PROFILE
PENCIL = get_task("pencil")


def _quiet(_: str) -> None:
    pass


def write_lab_episode(folder: Path, steps: int, seed: int, with_time: bool = False) -> dict[str, np.ndarray]:
    """Step pickles as the lab's collection code saved them; returns the raw arrays (steps first)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    raw = {
        tip: rng.integers(30_000, 42_000, size=(steps, P.taxels_per_tip, P.n_axes)).astype(np.float64)
        for tip in P.tip_names
    }
    joints = rng.normal(size=(steps, N_ALLEGRO_JOINTS))
    commands = joints + 0.05
    for t in range(steps):
        step = {f"tactile_{tip}": raw[tip][t] for tip in P.tip_names}
        step["hand_jnt_pos"] = joints[t]
        step["hand_jnt_cmd_pos"] = commands[t]
        if with_time:
            step["timestamp"] = 1000.0 + t * 0.05 + (0.002 if t % 3 == 0 else 0.0)
        with open(folder / f"step_{t}.pkl", "wb") as f:  # step_2 must sort before step_10
            pickle.dump(step, f)
    flat = np.concatenate([raw[tip].reshape(steps, -1) for tip in P.tip_names], axis=1)
    return {"raw": flat, "q": joints, "cmd": commands}


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> tuple[Path, dict[str, dict]]:
    src = tmp_path_factory.mktemp("lab") / "pencil_raw"
    episodes = {
        "diameter=0.7/angle=-20/ep_0": write_lab_episode(src / "diameter=0.7" / "angle=-20" / "ep_0", 12, 1),
        "diameter=0.7/angle=-20/ep_1": write_lab_episode(src / "diameter=0.7" / "angle=-20" / "ep_1", 15, 2),
        "diameter=0.9/angle=0/ep_0": write_lab_episode(src / "diameter=0.9" / "angle=0" / "ep_0", 11, 3),
    }
    return src, episodes


@pytest.fixture(scope="module")
def imported(lab, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("imported") / "pencil"
    import_pickle.import_pickles(lab[0], out, task="pencil", baseline_frames=4, allow_pickle=True, report=_quiet)
    return out


def test_discover_orders_episodes_and_steps_by_number(lab):
    eps = import_pickle.discover(lab[0])
    assert [e.relative for e in eps] == list(lab[1])
    assert [p.name for p in eps[1].files][:3] == ["step_0.pkl", "step_1.pkl", "step_2.pkl"]
    assert eps[1].files[-1].name == "step_14.pkl"
    assert eps[2].path_condition == {"diameter": "0.9", "angle": "0"}


def test_import_needs_explicit_permission_and_refuses_code(lab, tmp_path):
    with pytest.raises(DatasetEditError, match="allow_pickle=true"):
        import_pickle.import_pickles(lab[0], tmp_path / "x", task="pencil", report=_quiet)
    lines: list[str] = []
    import_pickle.import_pickles(lab[0], tmp_path / "x", task="pencil", dry_run=True, report=lines.append)
    assert "3 episodes (38 step files)" in lines[0] and not (tmp_path / "x").exists()
    evil = tmp_path / "evil" / "ep"
    evil.mkdir(parents=True)
    with open(evil / "step_0.pkl", "wb") as f:
        pickle.dump(_Evil(), f)
    with pytest.raises(DatasetEditError, match="refused to load posix.system|refused to load os.system"):
        import_pickle.import_pickles(evil.parent, tmp_path / "y", task="self_touch", allow_pickle=True, report=_quiet)
    assert not (tmp_path / "pwned").exists() and not (tmp_path / "y").exists()


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


def test_import_converts_with_baseline_and_joint_subset(lab, imported):
    ds = load_stock(imported)
    assert ds.meta.total_episodes == 3 and ds.meta.total_frames == 38
    # Written as one group commit (DatasetWriter.write_episodes): one data file for the three episodes.
    assert len(list((imported / "data").rglob("*.parquet"))) == 1
    recs = sidecar.read_episodes(imported)
    assert [r.condition for r in recs] == [{"diameter": 0.7, "angle": -20}] * 2 + [{"diameter": 0.9, "angle": 0}]
    assert [r.split for r in recs] == ["train", "train", "test"]
    assert all(r.rig == "import" and r.extra["baseline_frames"] == 4 for r in recs)
    frames = export.read_frames(imported)
    for e, (rel, src) in zip(frames, lab[1].items()):
        baseline = src["raw"][:4].mean(axis=0)
        np.testing.assert_allclose(recs[e.episode_index].baseline, baseline)
        np.testing.assert_allclose(e.arrays["observation.tactile"], src["raw"] - baseline, atol=1e-2)
        active = list(P.active_joint_indices)
        np.testing.assert_array_equal(e.arrays["observation.state"], src["q"][:, active].astype(np.float32))
        np.testing.assert_array_equal(e.arrays["action"], src["cmd"][:, active].astype(np.float32))
        assert e.task == PENCIL.task_string(recs[e.episode_index].condition)
        assert recs[e.episode_index].extra["source"] == rel


def test_round_trip_import_export_compare(lab, imported, tmp_path):
    out = tmp_path / "pencil.npz"
    summary = export.export_npz(imported, out)
    assert summary.episodes == 3 and summary.max_steps == 15
    with np.load(out, allow_pickle=False) as z:  # readable without pickle
        data = {k: z[k] for k in z.files}
    assert data["observation.tactile"].shape == (3, 15, P.n_tactile)
    np.testing.assert_array_equal(data["lengths"], [12, 15, 11])
    for i, src in enumerate(lab[1].values()):
        n = len(src["q"])
        baseline = src["raw"][:4].mean(axis=0)
        np.testing.assert_allclose(data["observation.tactile"][i, :n], src["raw"] - baseline, atol=1e-2)
        q = src["q"][:, list(P.active_joint_indices)].astype(np.float32)
        np.testing.assert_array_equal(data["observation.state"][i, :n], q)
        # padding repeats the last real frame, and the mask says so
        np.testing.assert_array_equal(data["observation.state"][i, n:], np.repeat(q[-1:], 15 - n, axis=0))
        assert data["mask"][i].sum() == n
    # min-max bounds over the real steps only, shape [2, D]
    real = data["observation.tactile"][data["mask"]]
    np.testing.assert_array_equal(data["observation.tactile.bounds"], np.stack([real.min(0), real.max(0)]))
    assert json.loads(str(data["condition"][2])) == {"angle": 0, "diameter": 0.9}
    # and back: the dataset rebuilt from the .npz holds the same frames and records
    back = tmp_path / "back"
    from tasa_data.datasets.manage_cli import main

    assert main(["import", f"--source={out}", f"--output_root={back}"]) == 0
    for a, b in zip(export.read_frames(imported), export.read_frames(back)):
        assert a.task == b.task
        for key in a.arrays:
            np.testing.assert_array_equal(a.arrays[key], b.arrays[key])
    strip = lambda r: {**json.loads(r.to_json()), "recorded_at": None}  # noqa: E731
    assert [strip(r) for r in sidecar.read_episodes(back)] == [strip(r) for r in sidecar.read_episodes(imported)]


def test_export_one_split_keeps_relabelled_labels(tmp_path):
    root = tmp_path / "coin"
    specs = [
        Spec({"coin": "1yen", "slot": "left"}, source_id=1, outcome="success"),
        Spec({"coin": "1yen", "slot": "middle"}, source_id=2),
        Spec({"coin": "100yen", "slot": "right"}, source_id=3, split="test", length=7),
    ]
    written = make_dataset(root, "coin", specs, layout="lerobot")
    out = tmp_path / "test.npz"
    export.export_npz(root, out, split="test")
    data = export.load_npz(out)
    np.testing.assert_array_equal(data["episode_index"], [1, 2])
    np.testing.assert_array_equal(data["action"][1, :7], written[2]["action"])
    back = tmp_path / "back"
    export.import_npz(out, back, report=_quiet)
    assert [r.split for r in sidecar.read_episodes(back)] == ["test", "test"]  # not the catalogue's "train"
    with pytest.raises(DatasetEditError, match="must end in .npz"):
        export.export_npz(root, tmp_path / "x.npy")


def test_npz_with_pickled_objects_is_refused(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, meta=np.array([{"format": "tasa-npz-1"}], dtype=object))
    with pytest.raises(DatasetEditError, match="without pickle"):
        export.load_npz(bad)
    assert zipfile.is_zipfile(bad)


def test_lab_20hz_pickles_import_then_resample_to_10hz(tmp_path):
    from tasa_data.datasets.resample import resample

    src = tmp_path / "raw" / "ep_0"
    lab = write_lab_episode(src, 21, seed=7, with_time=True)
    at20 = tmp_path / "at20"
    import_pickle.import_pickles(
        src.parent, at20, task="self_touch", fps=20, baseline_frames=0, allow_pickle=True, report=_quiet
    )
    tick = export.read_frames(at20)[0].arrays["timing.tick_ns"][:, 0]
    assert tick[1] - tick[0] == 48_000_000  # the recorded step times, not a synthetic grid
    at10 = tmp_path / "at10"
    resample(at20, at10, fps=10, report=_quiet)
    e = export.read_frames(at10)[0]
    assert e.length == 11
    np.testing.assert_array_equal(e.arrays["observation.tactile"], lab["raw"][::2].astype(np.float32))
    assert sidecar.read_episodes(at10)[0].baseline is None  # baseline_frames=0: raw counts kept
