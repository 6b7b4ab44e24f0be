"""The rig config: which backend builds each device, its driver config, and how fresh each stream must be.

This is the `devices:` section of a rig YAML/JSON file (and `tasa-record --devices.<device>.<field>`),
parsed by draccus like every config of the toolkit. `RigConfig.with_backend` puts every device on one
backend (`--rig sim` / `--rig fake`); `StreamBounds` is `--bounds.<stream>`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from tasa_data.datasets.sidecar import CameraSpec
from tasa_data.drivers.allegro.driver import AllegroConfig
from tasa_data.drivers.dynamixel.driver import DynamixelLeaderConfig
from tasa_data.drivers.xela.driver import XelaConfig
from tasa_data.recorders.camera import CameraConfig

DEVICES = ("leader", "allegro", "xela", "camera")
RIG_KINDS = ("real", "sim", "fake")
READER_ISOLATION = ("process", "thread")


@dataclass
class LeaderDevice:
    """The Dynamixel leader: which backend builds it and the driver config (port, ids, calibration)."""

    backend: str = "real"
    config: DynamixelLeaderConfig = field(default_factory=DynamixelLeaderConfig)


@dataclass
class AllegroDevice:
    """The Allegro hand: which backend builds it and the driver config (CAN interface and channel)."""

    backend: str = "real"
    config: AllegroConfig = field(default_factory=AllegroConfig)


@dataclass
class XelaDevice:
    """The XELA sensors: which backend builds them and the driver config (server URL, fingertip map)."""

    backend: str = "real"
    config: XelaConfig = field(default_factory=XelaConfig)


@dataclass
class CameraDevice:
    """A webcam filming the trials: which backend builds it (real: lerobot's OpenCV camera; fake/sim: a
    synthetic pattern) and its config (index or path, size, rate, video codec)."""

    backend: str = "real"
    config: CameraConfig = field(default_factory=CameraConfig)


@dataclass
class RigConfig:
    """One backend and driver config per device (the `devices:` section of a rig YAML/JSON file)."""

    leader: LeaderDevice = field(default_factory=LeaderDevice)
    allegro: AllegroDevice = field(default_factory=AllegroDevice)
    xela: XelaDevice = field(default_factory=XelaDevice)
    # Optional webcam recorded as the video feature observation.images.<name>; None: no camera.
    camera: CameraDevice | None = None
    # Simulated world preset (backend `sim` only).
    sim_preset: str = "default"
    # Where the leader's sync-read loop and the XELA client run: "process" (each in a reader process of its own,
    # publishing into shared memory, out of reach of the recorder's GIL; on fake rigs the fake devices run there
    # too) or "thread" (threads of the recorder, as before).
    reader_isolation: str = "process"

    def __post_init__(self) -> None:
        if self.reader_isolation not in READER_ISOLATION:
            raise ValueError(f"reader_isolation must be one of {READER_ISOLATION}, got {self.reader_isolation!r}")

    def with_backend(self, backend: str) -> RigConfig:
        """The same config with every device on one backend (`--rig sim` / `--rig fake`)."""
        self.leader.backend = self.allegro.backend = self.xela.backend = backend
        if self.camera is not None:
            self.camera.backend = backend
        return self

    def camera_specs(self) -> list[CameraSpec]:
        """The cameras the dataset records (name, frame size, encoder), [] without a camera."""
        return [] if self.camera is None else [self.camera.config.spec()]


@dataclass
class StreamBounds:
    """How old each stream's latest sample may be at a tick (s) before it counts as stale."""

    follower: float = 0.05
    action: float = 0.05
    tactile: float = 0.1
    leader: float = 0.1
    # The camera's latest frame (rig config with a camera only); a 30 fps camera renews it every 33 ms.
    camera: float = 0.1
