"""The TaSA leader as a LeRobot Teleoperator: the Dynamixel leader's calibrated follower joint targets.

Wraps the toolkit's `DynamixelLeader` (real, or the simulated operator's leader of the shared simulated
rig). `get_action()` is `DynamixelLeader.follower_targets()` by joint name (`index_0.pos`, ...): calibrated
and clipped to the follower's limits. `calibrate()` runs the toolkit's leader calibration (a known pose,
GELLO-style right-angle offsets) and saves the calibration JSON; on the real rig it asks the person to hold
the pose (`calibration_dialogue`, the only terminal I/O), on the simulated rig it is non-interactive.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.teleoperators.teleoperator import Teleoperator
from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected

from tasa_data.drivers.dynamixel.calibration import LeaderCalibrationError
from tasa_data.drivers.dynamixel.calibration import average_leader_angles as _average_leader_angles
from tasa_data.drivers.errors import DriverError
from tasa_data.hand import HandProfile, get_profile
from tasa_data.lerobot_devices.config_tasa_leader import TasaLeaderConfig
from tasa_data.lerobot_devices.exit_guard import disconnect_at_exit
from tasa_data.lerobot_devices.tasa_follower import joint_keys

log = logging.getLogger(__name__)

# Leader calibrations saved by calibrate() without a calibration_path go beside lerobot's own files, under a
# name lerobot's loader never reads (it parses `<id>.json` as motor calibrations).
CALIBRATION_SUFFIX = ".tasa_leader.json"


class LeaderTeleopError(DriverError):
    """The leader cannot give an action or be calibrated; the message says what to check."""


def average_leader_angles(leader: Any, seconds: float, timeout_s: float = 5.0) -> np.ndarray:
    """Mean leader angles over `seconds` (the toolkit's calibration helper, with this adapter's error type)."""
    try:
        return _average_leader_angles(leader, seconds, timeout_s)
    except LeaderCalibrationError as e:
        raise LeaderTeleopError(str(e)) from None


def calibration_dialogue(
    profile: HandProfile,
    pose: np.ndarray,
    ask: Callable[[str], str] = input,
    say: Callable[[str], None] = print,
) -> None:
    """Ask the person to hold the leader in `pose` (follower degrees shown) and press Enter."""
    header = " ".join(f"{name:>8}" for name in profile.joint_names)
    values = " ".join(f"{v:8.1f}" for v in np.rad2deg(pose))
    say(f"Place the leader in this pose (follower degrees):\n  {header}\n  {values}")
    try:
        ask("Hold it there and press Enter (Ctrl-C aborts) ")
    except EOFError:
        raise LeaderTeleopError("stdin closed before Enter was pressed: nothing calibrated") from None


class TasaLeader(Teleoperator):
    """The Dynamixel leader as a LeRobot teleoperator; `rig=sim` takes the shared simulated rig's leader."""

    config_class = TasaLeaderConfig
    name = "tasa_leader"

    def __init__(self, config: TasaLeaderConfig):
        super().__init__(config)
        self.config = config
        self.profile = get_profile(config.profile)
        self.leader: Any = None
        self._lease: Any = None
        self._unguard: Any = None
        self._joint_keys = joint_keys(self.profile)
        # Overridable for scripted use; the default is the terminal (lerobot-calibrate is interactive).
        self.ask: Callable[[str], str] = input
        self.say: Callable[[str], None] = print

    # ----- features -----
    @cached_property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(self._joint_keys, float)

    @cached_property
    def feedback_features(self) -> dict[str, type]:
        return {}

    # ----- lifecycle -----
    @property
    def is_connected(self) -> bool:
        # True while the driver is held, even after a reader fault, so disconnect() always cleans up.
        return self.leader is not None

    @property
    def is_calibrated(self) -> bool:
        return self.leader is not None and self.leader.calibration is not None

    @property
    def sim(self) -> Any:
        """The simulated rig in use (rig=sim), else None."""
        return None if self._lease is None else self._lease.sim

    @property
    def calibration_path(self) -> Path:
        """Where calibrate() saves: --teleop.leader.calibration_path, else beside lerobot's calibration files."""
        if self.config.leader.calibration_path:
            return Path(self.config.leader.calibration_path)
        return self.calibration_dir / f"{self.id or 'default'}{CALIBRATION_SUFFIX}"

    def _build(self) -> None:
        from tasa_data.drivers.dynamixel.driver import DynamixelLeader

        c = self.config
        if c.rig == "sim":
            from tasa_data.lerobot_devices.shared_sim import lease

            self._lease = lease(c.sim, c.profile, role="leader")
            sim = self._lease.sim
            cfg = sim.leader_config()  # carries the simulated leader's own calibration file
            if c.leader.calibration_path and Path(c.leader.calibration_path).is_file():
                cfg.calibration_path = c.leader.calibration_path  # e.g. one saved by lerobot-calibrate on rig=sim
            self.leader = DynamixelLeader(cfg, serial=sim.leader_serial(), profile=self.profile)
        else:
            # The driver loads its calibration file; one that does not exist yet is where calibrate() will save.
            cfg = replace(
                c.leader, calibration_path=str(self.calibration_path) if self.calibration_path.is_file() else None
            )
            self.leader = DynamixelLeader(cfg, profile=self.profile)

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        """Open the leader and start its reader; calibrate first if there is no calibration and `calibrate`."""
        try:
            self._build()
            # After _build: atexit runs last-in first-out, so this device disconnects before its world stops.
            self._unguard = disconnect_at_exit(self)
            self.leader.connect()
            self._wait_sample()
            if not self.is_calibrated:
                if not calibrate:
                    log.warning("%s has no calibration: get_action() fails until calibrate() runs", self)
                else:
                    self.calibrate()
        except BaseException:
            self._shutdown()
            raise
        self.configure()
        log.info("%s connected (rig=%s, calibration %s)", self, self.config.rig, self.calibration_id)

    def _wait_sample(self) -> None:
        deadline = time.monotonic() + self.config.ready_timeout_s
        while self.leader.latest() is None:
            self.leader.check()
            if time.monotonic() > deadline:
                raise LeaderTeleopError(
                    f"no leader sample within {self.config.ready_timeout_s:g} s after connect: {self.leader.health()}"
                )
            time.sleep(0.005)

    @property
    def calibration_id(self) -> str | None:
        cal = None if self.leader is None else self.leader.calibration
        return None if cal is None else cal.id

    def calibrate(self) -> None:
        """Calibrate the leader against a known pose with the toolkit's code, save the JSON, and use it.

        Real rig: the person holds the leader in the pose (--teleop.calibration_pose_deg, default home) and
        presses Enter. Simulated rig: non-interactive; the simulated operator holds the leader still and the
        pose is the one the simulator knows it is in (the configured pose is not used).
        """
        if self.leader is None:
            raise LeaderTeleopError(f"{self} is not connected: connect(calibrate=False) first")
        from tasa_data.drivers.dynamixel.calibration import calibrate as fit_calibration

        c, profile = self.config, self.profile
        pose = profile.home_pose.copy()
        if c.calibration_pose_deg is not None:
            pose = np.deg2rad(np.asarray(c.calibration_pose_deg, dtype=np.float64))
            if pose.shape != (profile.n_joints,) or np.any(pose != profile.clip_to_limits(pose)):
                raise LeaderTeleopError(
                    f"--teleop.calibration_pose_deg needs {profile.n_joints} angles within the follower's limits, "
                    f"got {c.calibration_pose_deg}"
                )
        signs = np.ones(profile.n_joints) if c.calibration_signs is None else np.asarray(c.calibration_signs, float)
        if signs.shape != (profile.n_joints,) or np.any(np.abs(signs) != 1.0):
            raise LeaderTeleopError(f"--teleop.calibration_signs needs {profile.n_joints} values of +1 or -1")
        sim = self.sim
        if sim is None:
            calibration_dialogue(profile, pose, self.ask, self.say)
            angles = average_leader_angles(self.leader, c.calibration_average_s)
        else:
            # The simulated person holds the leader still wherever it is, and the simulator knows which follower
            # pose that is (the simulated leader's assembly); nothing is asked.
            sim.set_operator_enabled(False)
            try:
                time.sleep(2.0 / max(self.leader.config.read_hz, 1.0))  # let a sample of the held pose arrive
                angles = average_leader_angles(self.leader, c.calibration_average_s)
            finally:
                sim.set_operator_enabled(True)
            pose = profile.clip_to_limits(sim.calibration.to_follower(angles))
            self.say(f"rig=sim: the simulated operator holds the leader at {np.rad2deg(pose).round(1).tolist()} deg")
        cal = fit_calibration(
            angles,
            pose,
            signs=signs,
            offset_step=math.radians(c.calibration_offset_step_deg),
            servo_ids=self.leader.ids,
            joint_names=profile.joint_names,
        )
        worst = max(abs(math.degrees(r)) for r in cal.residuals)
        path = cal.save(self.calibration_path)
        self.leader.set_calibration(cal)
        self.say(f"Saved leader calibration {cal.id} to {path} (largest residual {worst:.1f} deg)")
        if worst > 15.0:
            self.say(
                "WARNING: a joint is far off the pose after right-angle offsets: check the pose, the signs and how "
                "that servo's horn is mounted (or --teleop.calibration_offset_step_deg=0)"
            )

    def configure(self) -> None:
        """Nothing to configure: the driver sets torque off and the return delay at connect."""

    # ----- data -----
    @check_if_not_connected
    def get_action(self) -> dict[str, float]:
        """The leader's follower joint targets (rad, calibrated, clipped to the follower's limits) by name."""
        self.leader.check()
        out = self.leader.follower_targets()
        if out is None:
            raise LeaderTeleopError(
                f"{self} has no calibration: run lerobot-calibrate --teleop.type=tasa_leader, or give "
                "--teleop.leader.calibration_path"
            )
        return dict(zip(self._joint_keys, np.asarray(out[0], dtype=np.float64).tolist()))

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        """The leader is passive (torque off): there is no feedback to give."""

    def disconnect(self) -> None:
        """Stop the reader and close the port (the servos stay torque-off); release the simulated rig. Idempotent."""
        if self.leader is None:
            return
        self._shutdown()
        log.info("%s disconnected", self)

    def _shutdown(self) -> None:
        leader, lease, unguard = self.leader, self._lease, self._unguard
        self.leader = self._lease = self._unguard = None
        if unguard is not None:
            unguard()
        try:
            if leader is not None:
                leader.disconnect()
        finally:
            if lease is not None:
                lease.release()
