"""Stock lerobot commands drive the TaSA plugins on the simulated rig: teleoperate, record (then load), calibrate."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tasa_data.hand import DEFAULT_PROFILE as P

BIN = Path(sys.executable).parent
PLUGINS = [
    "--robot.discover_packages_path=tasa_data.lerobot_devices",
    "--robot.type=tasa_follower",
    "--robot.rig=sim",
    "--robot.baseline_s=0.3",
    "--teleop.discover_packages_path=tasa_data.lerobot_devices",
    "--teleop.type=tasa_leader",
    "--teleop.rig=sim",
]
TIMEOUT_S = 240


def lerobot_env(tmp: Path) -> dict[str, str]:
    """Environment for the stock lerobot commands: offline, headless, caches under tmp."""
    env = dict(os.environ)
    for name in ("DISPLAY", "WAYLAND_DISPLAY"):
        env.pop(name, None)
    env.update(
        HF_HUB_OFFLINE="1",
        HF_DATASETS_OFFLINE="1",
        HF_LEROBOT_HOME=str(tmp / "lerobot-home"),
        HF_LEROBOT_CALIBRATION=str(tmp / "lerobot-calibration"),
        MPLBACKEND="Agg",
        OMP_NUM_THREADS="1",
    )
    return env


def run(cmd: list[str], tmp: Path, host_floor=None) -> subprocess.CompletedProcess:
    """Run a stock command; with host_floor, a timing fault on a starved host (the simulated hand's watchdog: it
    streams from a Python thread of the command) skips the test with the host's figures instead of failing it."""
    r = subprocess.run(
        cmd,
        env=lerobot_env(tmp),
        cwd=tmp,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    if r.returncode != 0 and host_floor is not None:
        host_floor.excuse(f"{Path(cmd[0]).name} exited {r.returncode}", r.stderr)
    assert r.returncode == 0, f"{cmd[0]} exited {r.returncode}:\n{r.stderr[-4000:]}"
    return r


@pytest.mark.e2e
def test_stock_teleoperate_runs_on_one_shared_simulated_world(tmp_path, host_floor):
    r = run([str(BIN / "lerobot-teleoperate"), *PLUGINS, "--teleop_time_s=3", "--fps=30"], tmp_path, host_floor)
    log = r.stderr
    # One world for both devices, started once and stopped once after both disconnected.
    assert log.count("'default') started") == 1 and log.count("'default') stopped") == 1
    assert "TasaLeader connected (rig=sim" in log and "TasaFollower connected (rig=sim)" in log
    assert "servos off" in log  # the hand's shut-down sequence ran
    assert "still connected at exit" not in log
    assert r.stdout.count("Teleop loop time") >= 10


@pytest.mark.e2e
def test_stock_record_writes_a_dataset_lerobot_loads(tmp_path, host_floor):
    from lerobot.datasets import LeRobotDataset

    root = tmp_path / "recorded"
    fps, seconds = 10, 3
    cmd = [
        str(BIN / "lerobot-record"),
        *PLUGINS,
        "--dataset.repo_id=local/tasa_sim",
        "--dataset.no_stamp=true",
        f"--dataset.root={root}",
        "--dataset.single_task=self-touch on the simulated rig",
        "--dataset.num_episodes=1",
        f"--dataset.episode_time_s={seconds}",
        "--dataset.reset_time_s=0",
        f"--dataset.fps={fps}",
        "--dataset.video=false",
        "--dataset.push_to_hub=false",
        "--display_data=false",
        "--play_sounds=false",
    ]
    run(cmd, tmp_path, host_floor)

    ds = LeRobotDataset("local/tasa_sim", root=root)
    assert ds.num_episodes == 1
    # The loop sleeps out each period and never catches up, so a loaded host records fewer frames, never more.
    assert ds.num_frames <= fps * seconds + 1
    if ds.num_frames < fps * seconds * 0.4:
        host_floor.excuse(f"lerobot-record's relative-sleep loop recorded {ds.num_frames} of {fps * seconds} frames")
    assert fps * seconds * 0.4 <= ds.num_frames
    joints = [f"{n}.pos" for n in P.joint_names]
    state = ds.features["observation.state"]
    assert state["names"] == joints + list(P.tactile_names)  # stock recording: taxels flattened into the state
    assert "observation.tactile" not in ds.features
    assert ds.features["action"]["names"] == joints
    assert ds.meta.robot_type == "tasa_follower"

    frames = [ds[i] for i in range(ds.num_frames)]
    obs = np.stack([f["observation.state"].numpy() for f in frames])
    action = np.stack([f["action"].numpy() for f in frames])
    q, tactile = obs[:, : P.n_joints], obs[:, P.n_joints :]
    lo, hi = P.joint_limits.T
    assert np.all(action >= lo - 1e-5) and np.all(action <= hi + 1e-5)
    assert np.all(q >= lo - 0.05) and np.all(q <= hi + 0.05)
    assert np.ptp(action, axis=0).max() > 0.01  # the simulated operator moved the leader
    assert np.median(np.abs(tactile)) < 1_000  # baseline-subtracted counts, not raw (~32k)
    assert frames[0]["task"] == "self-touch on the simulated rig"


@pytest.mark.e2e
def test_lerobot_calibrate_entry_calibrates_the_simulated_leader(tmp_path):
    from tasa_data.drivers.dynamixel.calibration import LeaderCalibration

    entry = [sys.executable, "-m", "tasa_data.lerobot_devices.calibrate"]
    r = run([*entry, *PLUGINS[4:], "--teleop.id=lab"], tmp_path)
    saved = tmp_path / "lerobot-calibration" / "teleoperators" / "tasa_leader" / "lab.tasa_leader.json"
    cal = LeaderCalibration.load(saved, P)
    assert cal.id in r.stdout
    assert max(abs(x) for x in cal.residuals) < 1e-3
