"""tasa-calibrate: calibrate the Dynamixel leader against a known pose, save it, and show live follower targets.

The person places the leader in the calibration pose (the follower's home pose unless `--pose_deg`
gives one) and presses Enter; the command averages the leader's angles, resolves each joint's offset
GELLO-style, saves the calibration JSON (with a fresh id), then prints the follower targets the
calibration gives for `--verify_s` seconds (Ctrl-C stops early). `--fake=true` runs it against the
fake servo chain: a leader assembled with unknown right-angle offsets, held in the pose.

    tasa-calibrate --leader.port=/dev/ttyUSB0 --leader.baudrate=4000000 --output=calibration/leader.json
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from tasa_data.cli import CliError, run_main
from tasa_data.drivers.dynamixel.calibration import (
    LeaderCalibration,
    LeaderCalibrationError,
    average_leader_angles,
    calibrate,
)
from tasa_data.drivers.dynamixel.driver import DynamixelLeader, DynamixelLeaderConfig
from tasa_data.drivers.errors import DriverError
from tasa_data.hand import HandProfile, get_profile

if TYPE_CHECKING:
    from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain

PROG = "tasa-calibrate"
# A residual this large (deg) after the right-angle offsets means a wrong pose or a misassembled horn.
WARN_RESIDUAL_DEG = 15.0


@dataclass
class CalibrateConfig:
    """Options of tasa-calibrate."""

    # The leader: port, baud rate, servo IDs in profile order (calibration_path is ignored here).
    leader: DynamixelLeaderConfig = field(default_factory=DynamixelLeaderConfig)
    # Hand profile name ("default": index + thumb; "four_finger").
    profile: str = "default"
    # Where to write the calibration JSON (give it to the recorder as --leader.calibration_path).
    output: str = "calibration/leader.json"
    # Calibration pose, follower degrees per active joint (profile order); default: the home pose.
    pose_deg: list[float] | None = None
    # Direction of each leader joint relative to the follower's (+1 / -1 per joint); default all +1.
    signs: list[float] | None = None
    # Optional per-joint scale (follower rad per leader rad); default 1.
    scales: list[float] | None = None
    # Offsets are multiples of this (deg); 90 as GELLO; 0 takes the exact offset of the pose.
    offset_step_deg: float = 90.0
    # Seconds of leader samples averaged in the pose.
    average_s: float = 0.3
    # Seconds of live follower targets printed after saving (0 skips; Ctrl-C stops early).
    verify_s: float = 5.0
    # Lines per second while verifying.
    print_hz: float = 4.0
    # Run against the fake servo chain instead of a U2D2.
    fake: bool = False
    # Seed of the fake leader's hidden assembly offsets.
    fake_seed: int = 0
    log_level: str = "INFO"


def _per_joint(values: list[float] | None, n: int, name: str, default: float) -> npt.NDArray[np.float64]:
    if values is None:
        return np.full(n, default)
    if len(values) != n:
        raise CliError(f"--{name} has {len(values)} values, the profile has {n} joints")
    return np.asarray(values, dtype=np.float64)


def _fake_leader(
    cfg: CalibrateConfig, profile: HandProfile, pose: npt.NDArray[np.float64], signs: npt.NDArray[np.float64]
) -> tuple[FakeDynamixelChain, LeaderCalibration]:
    """A fake chain whose leader was assembled with random right-angle offsets and whole turns, held in `pose`."""
    from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain

    ids = cfg.leader.resolved_ids(profile)
    rng = np.random.default_rng(cfg.fake_seed)
    n = len(ids)
    hidden = LeaderCalibration(
        id="fake-assembly",
        signs=tuple(signs),
        offsets=tuple(rng.integers(-4, 5, n) * math.pi / 2 + rng.normal(0.0, 0.03, n)),
        scales=(1.0,) * n,
    )
    chain = FakeDynamixelChain(ids, seed=cfg.fake_seed)
    chain.set_positions(hidden.follower_to_counts(pose).tolist())
    return chain, hidden


def _wiggle(
    chain: FakeDynamixelChain, hidden: LeaderCalibration, pose: npt.NDArray[np.float64], profile: HandProfile
) -> None:
    """After calibration, move the fake leader slowly about the pose so the verification shows motion."""
    t0 = time.monotonic()
    amp = 0.25 * (profile.joint_limits[:, 1] - profile.joint_limits[:, 0])

    def source(t: float) -> list[int]:
        q = profile.clip_to_limits(pose + amp * math.sin(2.0 * math.pi * 0.5 * (t - t0)))
        return [int(c) for c in hidden.follower_to_counts(q)]

    chain.set_position_source(source)


def _leader_angles(leader: DynamixelLeader, seconds: float) -> npt.NDArray[np.float64]:
    try:
        return average_leader_angles(leader, seconds)
    except LeaderCalibrationError as e:
        raise CliError(str(e)) from None


def _fmt(values_rad: npt.NDArray[np.float64]) -> str:
    return " ".join(f"{v:8.1f}" for v in np.rad2deg(values_rad))


def run(cfg: CalibrateConfig) -> int:
    try:
        profile = get_profile(cfg.profile)
    except ValueError as e:
        raise CliError(str(e)) from None
    n = profile.n_joints
    pose = np.deg2rad(_per_joint(cfg.pose_deg, n, "pose_deg", 0.0)) if cfg.pose_deg else profile.home_pose.copy()
    signs = _per_joint(cfg.signs, n, "signs", 1.0)
    if np.any(np.abs(signs) != 1.0):
        raise CliError(f"--signs {signs.tolist()} must each be 1 or -1")
    scales = _per_joint(cfg.scales, n, "scales", 1.0)
    if np.any(pose != profile.clip_to_limits(pose)):
        raise CliError(f"--pose_deg {np.rad2deg(pose).round(1).tolist()} is outside the follower's joint limits")
    if cfg.offset_step_deg < 0:
        raise CliError(f"--offset_step_deg={cfg.offset_step_deg} must be >= 0")

    leader_cfg = replace(cfg.leader, calibration_path=None)
    chain: FakeDynamixelChain | None = None
    hidden: LeaderCalibration | None = None
    serial = None
    if cfg.fake:
        chain, hidden = _fake_leader(cfg, profile, pose, signs)
        serial = chain.serial()
        leader_cfg = replace(leader_cfg, port="fake-u2d2")
    leader = DynamixelLeader(leader_cfg, serial=serial, profile=profile)
    header = " ".join(f"{name:>8}" for name in profile.joint_names)
    with leader:
        print(f"Leader on {leader.port_name}: servo IDs {list(leader.ids)} for joints {list(profile.joint_names)}")
        print("Place the leader in this pose (follower degrees):")
        print(f"  {header}\n  {_fmt(pose)}")
        try:
            input("Hold it there and press Enter (Ctrl-C aborts) ")
        except EOFError:
            raise CliError("stdin closed before Enter was pressed: nothing calibrated") from None
        angles = _leader_angles(leader, cfg.average_s)
        cal = calibrate(
            angles,
            pose,
            signs=signs,
            scales=scales,
            offset_step=math.radians(cfg.offset_step_deg),
            servo_ids=leader.ids,
            joint_names=profile.joint_names,
        )
        print(f"  {'joint':<10} {'leader':>8} {'offset':>8} {'residual':>8}   (deg)")
        worst = 0.0
        for name, a, o, r in zip(profile.joint_names, angles, cal.offsets, cal.residuals):
            print(f"  {name:<10} {math.degrees(a):8.1f} {math.degrees(o):8.1f} {math.degrees(r):8.1f}")
            worst = max(worst, abs(math.degrees(r)))
        if worst > WARN_RESIDUAL_DEG:
            print(
                f"WARNING: a joint is {worst:.0f} deg off the pose after right-angle offsets: check the pose, the "
                "signs, and how that servo's horn is mounted (or use --offset_step_deg=0)"
            )
        path = cal.save(cfg.output)
        print(f"Saved leader calibration {cal.id} to {path}")
        if cfg.verify_s <= 0:
            return 0
        leader.set_calibration(cal)
        if chain is not None and hidden is not None:
            _wiggle(chain, hidden, pose, profile)
        print(f"Live follower targets (deg) for {cfg.verify_s:g} s; move the leader, Ctrl-C stops:")
        print(f"  {header}")
        end = time.monotonic() + cfg.verify_s
        period = 1.0 / max(cfg.print_hz, 0.1)
        try:
            while time.monotonic() < end:
                leader.check()
                out = leader.follower_targets()
                if out is not None:
                    print(f"  {_fmt(out[0])}", flush=True)
                time.sleep(period)
        except KeyboardInterrupt:
            print("stopped")
    return 0


def _run_checked(cfg: CalibrateConfig) -> int:
    try:
        return run(cfg)
    except DriverError as e:
        raise CliError(str(e)) from None


def main(argv: list[str] | None = None) -> int:
    import draccus

    try:
        return run_main(_run_checked, CalibrateConfig, PROG, argv)
    except draccus.utils.ParsingError as e:
        # A config value rejected by its dataclass (e.g. duplicate IDs): one line, not a traceback.
        print(f"{PROG}: error: {e.__cause__ or e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
