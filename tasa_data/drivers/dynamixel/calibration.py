"""Leader-to-follower joint mapping: per-joint sign, offset and scale, resolved GELLO-style from a known pose.

The follower target of joint j is `sign_j * scale_j * (leader_angle_j - offset_j)`, then clipped to the
follower's joint limits from the hand profile. The offsets come from one calibration pose: the person
puts the leader in a pose whose follower angles are known (the profile's home pose by default) and each
offset becomes the multiple of pi/2 (GELLO's assumption: horns mounted at right angles; the leader's
multi-turn count supplies the 2 pi unwrap) that maps the measured leader angle closest to the known
angle. Saved as a small JSON file with a fresh `id`, which recorded episodes carry.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
import uuid
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tasa_data.drivers.dynamixel.protocol import RAD_PER_COUNT, DynamixelError
from tasa_data.hand import HandProfile

CALIBRATION_FORMAT = 1
GELLO_OFFSET_STEP_RAD = math.pi / 2


class LeaderCalibrationError(DynamixelError, ValueError):
    """A leader calibration file or value is unusable; the message names the file and the field."""


@dataclass(frozen=True)
class LeaderCalibration:
    """Per-joint sign, offset (rad) and scale mapping leader angles to follower joint targets (profile order).

    id: a fresh identifier per calibration, stored with every episode recorded under it.
    servo_ids / joint_names: what the calibration was made for (checked when a driver loads it).
    pose: the follower angles (rad) of the calibration pose; residuals: follower error at that pose (rad).
    """

    id: str
    signs: tuple[float, ...]
    offsets: tuple[float, ...]
    scales: tuple[float, ...]
    servo_ids: tuple[int, ...] = ()
    joint_names: tuple[str, ...] = ()
    pose: tuple[float, ...] = ()
    residuals: tuple[float, ...] = ()
    offset_step: float = GELLO_OFFSET_STEP_RAD
    created_at: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.offsets)
        for name in ("signs", "scales"):
            if len(getattr(self, name)) != n:
                raise LeaderCalibrationError(
                    f"leader calibration {self.id!r}: {name} has {len(getattr(self, name))} values, offsets {n}"
                )
        for name in ("servo_ids", "joint_names", "pose", "residuals"):
            values = getattr(self, name)
            if values and len(values) != n:
                raise LeaderCalibrationError(
                    f"leader calibration {self.id!r}: {name} has {len(values)} values, expected {n}"
                )
        if any(s not in (-1.0, 1.0) for s in self.signs):
            raise LeaderCalibrationError(f"leader calibration {self.id!r}: signs {self.signs} must each be +1 or -1")
        if any(not math.isfinite(v) or v == 0.0 for v in self.scales):
            raise LeaderCalibrationError(
                f"leader calibration {self.id!r}: scales {self.scales} must be finite, non-zero"
            )
        if any(not math.isfinite(v) for v in self.offsets):
            raise LeaderCalibrationError(f"leader calibration {self.id!r}: offsets {self.offsets} must be finite")

    @property
    def n_joints(self) -> int:
        return len(self.offsets)

    @property
    def _gain(self) -> npt.NDArray[np.float64]:
        return np.asarray(self.signs, dtype=np.float64) * np.asarray(self.scales, dtype=np.float64)

    def to_follower(self, angles: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Follower joint angles (rad, not clipped) for leader angles (rad); works on (..., n_joints)."""
        a = np.asarray(angles, dtype=np.float64)
        if a.shape[-1:] != (self.n_joints,):
            raise LeaderCalibrationError(f"expected {self.n_joints} leader angles, got shape {a.shape}")
        return np.asarray(self._gain * (a - np.asarray(self.offsets, dtype=np.float64)), dtype=np.float64)

    def follower_to_angles(self, q: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Leader angles (rad) that map to follower angles `q`: the inverse of `to_follower`."""
        qa = np.asarray(q, dtype=np.float64)
        if qa.shape[-1:] != (self.n_joints,):
            raise LeaderCalibrationError(f"expected {self.n_joints} follower angles, got shape {qa.shape}")
        return np.asarray(qa / self._gain + np.asarray(self.offsets, dtype=np.float64), dtype=np.float64)

    def follower_to_counts(self, q: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Leader Present Position counts (int64) that map to follower angles `q` (what a simulated operator sends)."""
        return np.rint(self.follower_to_angles(q) / RAD_PER_COUNT).astype(np.int64)

    def resolve_turns(self, angles: npt.ArrayLike, limits: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Whole leader turns (rad, multiples of 2 pi) that bring each mapped angle nearest its limits' centre.

        A servo's count restarts within one turn at power-up, so a joint whose range crosses the turn
        boundary comes back a turn away; the follower's range spans less than a turn, which makes the
        choice unique. Added to the leader angles before mapping.
        """
        a = np.asarray(angles, dtype=np.float64)
        centre = np.asarray(limits, dtype=np.float64).mean(axis=1)
        target_leader = centre / self._gain + np.asarray(self.offsets, dtype=np.float64)
        return np.asarray(2.0 * math.pi * np.rint((target_leader - a) / (2.0 * math.pi)), dtype=np.float64)

    # ----- files -----
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["format"] = CALIBRATION_FORMAT
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "calibration") -> LeaderCalibration:
        d = dict(d)
        d.pop("format", None)
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise LeaderCalibrationError(f"{source}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
        for key in ("id", "signs", "offsets", "scales"):
            if key not in d:
                raise LeaderCalibrationError(f"{source}: missing key {key!r}: re-run tasa-calibrate")
        try:
            for key in ("signs", "offsets", "scales", "pose", "residuals"):
                if key in d:
                    d[key] = tuple(float(v) for v in d[key])
            if "servo_ids" in d:
                d["servo_ids"] = tuple(int(v) for v in d["servo_ids"])
            if "joint_names" in d:
                d["joint_names"] = tuple(str(v) for v in d["joint_names"])
        except (TypeError, ValueError) as e:
            raise LeaderCalibrationError(f"{source}: bad value ({e}): re-run tasa-calibrate") from None
        return cls(**d)

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the calibration as JSON, atomically (a crash never leaves half a file)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(self.to_dict(), f, indent=2)
                f.write("\n")
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str], profile: HandProfile | None = None) -> LeaderCalibration:
        """Read a calibration file; with a profile, check it was made for the same joints."""
        path = Path(path)
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise LeaderCalibrationError(f"leader calibration file {path} does not exist: run tasa-calibrate") from None
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
            raise LeaderCalibrationError(
                f"leader calibration file {path} is unreadable ({e}): re-run tasa-calibrate"
            ) from None
        if not isinstance(d, dict):
            raise LeaderCalibrationError(f"leader calibration file {path} does not hold a JSON object")
        cal = cls.from_dict(d, source=f"leader calibration file {path}")
        if profile is not None:
            cal.check_profile(profile, source=str(path))
        return cal

    def check_profile(self, profile: HandProfile, source: str = "leader calibration") -> None:
        if self.n_joints != profile.n_joints or (self.joint_names and tuple(self.joint_names) != profile.joint_names):
            raise LeaderCalibrationError(
                f"{source} was made for joints {list(self.joint_names) or self.n_joints}, "
                f"the hand profile has {list(profile.joint_names)}: re-run tasa-calibrate"
            )


def calibrate(
    angles: npt.ArrayLike,
    pose: npt.ArrayLike,
    signs: npt.ArrayLike | None = None,
    scales: npt.ArrayLike | None = None,
    offset_step: float = GELLO_OFFSET_STEP_RAD,
    servo_ids: tuple[int, ...] = (),
    joint_names: tuple[str, ...] = (),
) -> LeaderCalibration:
    """Offsets that map the leader `angles` (rad, measured in the calibration pose) onto `pose` (rad).

    Each offset is the multiple of `offset_step` (pi/2 as GELLO; 0 for an exact offset) that brings
    `sign * scale * (angle - offset)` closest to the pose angle; the residual left is reported.
    """
    a = np.asarray(angles, dtype=np.float64)
    p = np.asarray(pose, dtype=np.float64)
    n = a.shape[0]
    if a.shape != (n,) or p.shape != (n,):
        raise LeaderCalibrationError(f"calibration needs one angle per joint: angles {a.shape}, pose {p.shape}")
    sg = np.ones(n) if signs is None else np.asarray(signs, dtype=np.float64)
    sc = np.ones(n) if scales is None else np.asarray(scales, dtype=np.float64)
    if sg.shape != (n,) or sc.shape != (n,):
        raise LeaderCalibrationError(f"calibration for {n} joints got {sg.shape[0]} signs and {sc.shape[0]} scales")
    if not np.all(np.isfinite(a)) or not np.all(np.isfinite(p)):
        raise LeaderCalibrationError("calibration angles and pose must be finite")
    exact = a - p / (sg * sc)
    if offset_step > 0:
        offsets = offset_step * np.rint(exact / offset_step)
    else:
        offsets = exact
    residuals = sg * sc * (a - offsets) - p
    return LeaderCalibration(
        id=uuid.uuid4().hex[:12],
        signs=tuple(float(s) for s in sg),
        offsets=tuple(float(o) for o in offsets),
        scales=tuple(float(s) for s in sc),
        servo_ids=tuple(int(i) for i in servo_ids),
        joint_names=tuple(joint_names),
        pose=tuple(float(x) for x in p),
        residuals=tuple(float(r) for r in residuals),
        offset_step=float(offset_step),
        created_at=datetime.now(UTC).isoformat(timespec="seconds"),
    )


def average_leader_angles(leader: Any, seconds: float, timeout_s: float = 5.0) -> npt.NDArray[np.float64]:
    """Mean leader angles (rad) over `seconds` of distinct samples (at least one), e.g. at the calibration pose.

    `leader` is a connected DynamixelLeader (anything with check(), latest() and health()); raises
    LeaderCalibrationError when no sample arrives within `timeout_s` after the window.
    """
    deadline = time.monotonic() + max(seconds, 0.0)
    give_up = deadline + timeout_s
    seen: dict[int, npt.NDArray[np.float64]] = {}
    while True:
        leader.check()
        s = leader.latest()
        if s is not None:
            seen[s.seq] = s.angles
        now = time.monotonic()
        if seen and now >= deadline:
            return np.asarray(np.mean(np.stack(list(seen.values())), axis=0), dtype=np.float64)
        if now > give_up:
            raise LeaderCalibrationError(f"no reading from the leader within {timeout_s:g} s: {leader.health()}")
        time.sleep(0.005)
