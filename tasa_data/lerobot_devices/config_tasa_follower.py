"""LeRobot config of the TaSA follower: the Allegro Hand V4 with XELA fingertips, real or simulated."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.robots.config import RobotConfig

from tasa_data.drivers.allegro.driver import AllegroConfig
from tasa_data.drivers.xela.driver import XelaConfig
from tasa_data.lerobot_devices.shared_sim import SimRigSpec

RIG_KINDS = ("real", "sim")


@RobotConfig.register_subclass("tasa_follower")
@dataclass
class TasaFollowerConfig(RobotConfig):
    """`--robot.type=tasa_follower`: which rig, the driver configs of the real one, the simulated world."""

    # "real": the hand on CAN and the XELA server; "sim": the simulated rig's hand and sensors.
    rig: str = "real"
    # Hand profile (active fingers, fingertips): "default" (index + thumb) or "four_finger".
    profile: str = "default"
    # Allegro driver (real rig): --robot.allegro.interface=socketcan --robot.allegro.channel=can0, PD gains, safety.
    allegro: AllegroConfig = field(default_factory=AllegroConfig)
    # XELA driver (real rig): --robot.xela.url=ws://127.0.0.1:5000 --robot.xela.fingertip_map=per_tip.
    xela: XelaConfig = field(default_factory=XelaConfig)
    # Simulated world (rig=sim); equal to --teleop.sim.* so the leader and the follower share one world.
    sim: SimRigSpec = field(default_factory=SimRigSpec)
    # Capture the tactile baseline at connect (fingers free!); off keeps raw counts until one is set.
    capture_baseline: bool = True
    # Seconds averaged for the baseline; None uses the XELA config's baseline_s.
    baseline_s: float | None = None
    # Seconds connect() waits for the first hand state and tactile frame.
    ready_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rig not in RIG_KINDS:
            raise ValueError(f"--robot.rig={self.rig!r}: choose one of {', '.join(RIG_KINDS)}")
        if self.baseline_s is not None and not self.baseline_s > 0:
            raise ValueError(f"--robot.baseline_s={self.baseline_s} must be positive (seconds)")
