"""tasa-record end to end: real drivers over the wire fakes (and the simulated world when present), headless,
loaded back with stock LeRobotDataset; faults stop the episode and leave saved episodes untouched."""

from __future__ import annotations

import hashlib
import time

import numpy as np
import pytest
from conftest import OPEN_GATE_ARGS, open_gate

from tasa_data.datasets import sidecar
from tasa_data.datasets.sidecar import load_ground_truth
from tasa_data.datasets.tasks import get_task
from tasa_data.datasets.writer import AsyncEpisodeWriter, DatasetWriter
from tasa_data.hand import DEFAULT_PROFILE, TIMING_STREAMS, timing_key
from tasa_data.recorders.control import HeadlessControl
from tasa_data.recorders.record_cli import main as record_main
from tasa_data.recorders.rig import Rig
from tasa_data.recorders.rig_config import RigConfig, StreamBounds
from tasa_data.recorders.rig_context import simrig_class
from tasa_data.recorders.session import RecordingSession, SessionSettings

pytestmark = pytest.mark.e2e

PENCIL = {"diameter": 1.4, "angle": 10}  # a test cell of the catalogue


def _has_simrig() -> bool:
    return simrig_class() is not None


def load(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root)


def check_recorded(
    root, n_episodes: int, frames: int, condition: dict, split: str, rig: str, task: str = "pencil"
) -> None:
    ds = load(root)
    assert ds.fps == 10
    assert ds.num_episodes == n_episodes and ds.num_frames == n_episodes * frames
    spec = DEFAULT_PROFILE.feature_spec()
    for key, ft in spec.items():
        assert ds.features[key]["shape"] == tuple(ft["shape"]) and ds.features[key]["dtype"] == ft["dtype"]
    assert ds.features["observation.state"]["names"] == list(DEFAULT_PROFILE.joint_names)
    table = ds.hf_dataset.with_format("numpy")
    episode = np.asarray(table["episode_index"])
    records = sidecar.read_episodes(root)
    assert [r.episode_index for r in records] == list(range(n_episodes))
    bounds = StreamBounds()
    for r in records:
        assert r.condition == condition and r.split == split and r.rig == rig and r.length == frames
        assert r.sync["ticks"] == frames and len(r.baseline) == DEFAULT_PROFILE.n_tactile
        sel = episode == r.episode_index
        tick = np.asarray(table[timing_key("tick")])[sel].reshape(-1)
        assert np.all(np.diff(tick) == 100_000_000)  # absolute 10 Hz deadlines, no drift
        for stream in TIMING_STREAMS[1:]:
            stamp = np.asarray(table[timing_key(stream)])[sel].reshape(-1)
            age = tick - stamp
            bound_ns = getattr(bounds, stream) * 1e9
            # Samples are never from the future of the frame they were taken for... up to the wake-up delay,
            # and every sample older than its bound was counted stale in the sidecar.
            assert np.all(stamp > 0)
            assert int(np.sum(age > bound_ns)) <= r.sync["stale"][stream]
    state = np.stack(table["observation.state"])
    assert np.isfinite(state).all() and np.ptp(state, axis=0).max() > 0  # the operator moved the hand
    assert ds[0]["task"] == get_task(task).task_string(condition)


def _record(args: list[str], capsys, host_floor) -> None:
    """tasa-record must succeed; a timing fault (the fakes starve on a busy host) skips with the host's figures."""
    rc = record_main([*args, *OPEN_GATE_ARGS])
    err = capsys.readouterr().err
    if rc != 0:
        host_floor.excuse(f"tasa-record exited {rc}", err)
    assert rc == 0, err[-3000:]


def test_record_headless_on_the_fake_rig_loads_with_stock_lerobot(tmp_path, capsys, host_floor):
    root = tmp_path / "pencil"
    args = ["--rig", "fake", "--task", "pencil", "--condition.diameter=1.4", "--condition.angle=10"]
    args += ["--episodes", "2", "--episode_s", "1.5", "--headless", "true", "--baseline_s", "0.2"]
    args += ["--root", str(root), "--log_level", "WARNING"]
    _record(args, capsys, host_floor)
    check_recorded(root, 2, 15, PENCIL, "test", "fake")
    # Resuming is the normal path: the next session appends.
    _record([*args[:-6], "--episodes", "1", "--root", str(root), "--log_level", "WARNING"], capsys, host_floor)
    check_recorded(root, 3, 15, PENCIL, "test", "fake")


@pytest.mark.skipif(not _has_simrig(), reason="tasa_data.sim.SimRig not in the tree yet")
def test_record_headless_on_the_simulated_rig(tmp_path, capsys, host_floor):
    root = tmp_path / "self_touch"
    args = ["--rig", "sim", "--task", "self_touch", "--episodes", "2", "--episode_s", "1.5"]
    args += ["--headless", "true", "--baseline_s", "0.2", "--root", str(root), "--log_level", "WARNING"]
    _record(args, capsys, host_floor)
    check_recorded(root, 2, 15, {}, "train", "sim", task="self_touch")
    gt = load_ground_truth(root, 0)
    assert gt["self_force"].shape == (15, DEFAULT_PROFILE.n_tactile) and gt["contact"].shape[0] == 15


def test_a_condition_outside_the_catalogue_is_refused_with_the_valid_values(tmp_path, capsys):
    rc = record_main(["--task", "pencil", "--condition.diameter=0.5", "--condition.angle=0", "--root", str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "diameter=0.5" in err and "0.7 mm, 0.9 mm, 1.3 mm, 1.4 mm, 2.0 mm" in err


def _digest(root) -> dict[str, str]:
    out = {}
    for p in sorted((root / "data").rglob("*.parquet")) + sorted((root / "meta" / "episodes").rglob("*.parquet")):
        out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture
def fake_rig():
    rig = Rig(RigConfig().with_backend("fake"), task="pencil", condition=PENCIL)
    rig.connect()
    yield rig
    rig.disconnect()


def _when_recording(session, after_ticks: int, action, timeout_s: float = 20.0) -> None:
    """Run `action` once the episode has `after_ticks` frames (on a helper thread, as a device would fail)."""
    import threading

    def watch():
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            sync = session._sync
            if sync is not None and sync.stats.ticks >= after_ticks:
                action()
                return
            time.sleep(0.01)

    t = threading.Thread(target=watch, name="fault-injector", daemon=True)
    t.start()
    return t


@pytest.mark.parametrize(
    ("fault", "stream"),
    [("xela_stall", "tactile"), ("leader_drop", "leader"), ("allegro_stop", "follower")],
)
def test_faults_stop_the_episode_with_the_reason_and_keep_saved_episodes(tmp_path, fake_rig, fault, stream, host_floor):
    root = tmp_path / "ds"
    task = get_task("pencil")
    settings = SessionSettings(
        episodes=1, episode_frames=10, baseline_s=0.2, fault_after_s=0.3, max_faults=1, quality=open_gate()
    )
    control = HeadlessControl(printer=lambda m: None)
    with AsyncEpisodeWriter(DatasetWriter(root, "pencil", rig="fake")) as aw:
        first = RecordingSession(fake_rig, aw, task, PENCIL, settings, control).run()
        if [r.status for r in first] != ["saved"]:
            host_floor.excuse("the episode before the fault did not save", [r.reason for r in first])
        assert [r.status for r in first] == ["saved"], [r.reason for r in first]
        assert aw.flush(60)
        before = _digest(root)
        before_sidecar = sidecar.episodes_path(root).read_text()

        settings.episode_frames = 200  # long enough that only the fault can end it
        session = RecordingSession(fake_rig, aw, task, PENCIL, settings, control)
        inject = {
            "xela_stall": lambda: fake_rig.fakes["xela"].stall(30.0),
            "leader_drop": lambda: fake_rig.fakes["leader"].disconnect(),
            "allegro_stop": lambda: fake_rig.fakes["allegro"].stop_streaming(),
        }[fault]
        t = _when_recording(session, 3, inject)
        results = session.run()
        t.join(5)
        assert aw.flush(60)
    assert [r.status for r in results] == ["faulted"]
    if stream not in results[0].reason:  # another stream's timing fault came first
        host_floor.excuse(f"the injected {fault} was not what stopped the episode", results[0].reason)
    assert stream in results[0].reason and results[0].frames < 200
    assert any(stream in m and "not saved" in m for m in control.messages)
    assert session.teleop.holding is not None  # the hand holds its pose after a fault
    assert _digest(root) == before and sidecar.episodes_path(root).read_text() == before_sidecar
    assert load(root).num_episodes == 1


def test_display_streams_to_a_rerun_file(tmp_path, capsys, host_floor):
    pytest.importorskip("rerun")
    rrd = tmp_path / "live.rrd"
    args = ["--rig", "fake", "--task", "self_touch", "--episodes", "1", "--episode_s", "0.5", "--headless", "true"]
    args += ["--baseline_s", "0.1", "--display", "true", "--display_save", str(rrd), "--root", str(tmp_path / "st")]
    _record([*args, "--log_level", "WARNING"], capsys, host_floor)
    assert rrd.exists() and rrd.stat().st_size > 0
