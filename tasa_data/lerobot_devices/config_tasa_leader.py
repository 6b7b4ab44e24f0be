"""LeRobot config of the TaSA leader: the Dynamixel leader on a U2D2, real or simulated."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.teleoperators.config import TeleoperatorConfig

from tasa_data.drivers.dynamixel.driver import DynamixelLeaderConfig
from tasa_data.lerobot_devices.shared_sim import SimRigSpec

RIG_KINDS = ("real", "sim")


@TeleoperatorConfig.register_subclass("tasa_leader")
@dataclass
class TasaLeaderConfig(TeleoperatorConfig):
    """`--teleop.type=tasa_leader`: which rig, the leader driver config of the real one, the simulated world."""

    # "real": the servo chain on the U2D2; "sim": the simulated operator's leader.
    rig: str = "real"
    # Hand profile (active joints): "default" (index + thumb) or "four_finger".
    profile: str = "default"
    # Leader driver (real rig): --teleop.leader.port=/dev/ttyUSB0 --teleop.leader.ids='[1,2,3,4,5,6,7,8]'
    # --teleop.leader.calibration_path=calibration/leader.json (the file lerobot-calibrate / tasa-calibrate write).
    leader: DynamixelLeaderConfig = field(default_factory=DynamixelLeaderConfig)
    # Simulated world (rig=sim); equal to --robot.sim.* so the leader and the follower share one world.
    sim: SimRigSpec = field(default_factory=SimRigSpec)
    # Calibration pose for calibrate(), follower degrees per active joint; None: the profile's home pose.
    calibration_pose_deg: list[float] | None = None
    # Direction of each leader joint relative to the follower's (+1 / -1 per joint); None: all +1.
    calibration_signs: list[float] | None = None
    # Calibration offsets are multiples of this (deg): 90 as GELLO; 0 takes the exact offset of the pose.
    calibration_offset_step_deg: float = 90.0
    # Seconds of leader samples averaged in the calibration pose.
    calibration_average_s: float = 0.3
    # Seconds connect() waits for the first leader sample.
    ready_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        if self.rig not in RIG_KINDS:
            raise ValueError(f"--teleop.rig={self.rig!r}: choose one of {', '.join(RIG_KINDS)}")
