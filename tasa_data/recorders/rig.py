"""The rig: the leader, the Allegro hand, the XELA sensors and an optional camera, each built by a named backend.

A small registry maps (device, backend name) to a constructor, as python-can maps interface names to bus
classes: `real` builds the driver from its config (ports, channel, URL), `fake` starts the driver's
wire-level fake on loopback and connects the real driver to it, `sim` takes the driver configs from the
simulated world (`tasa_data.sim.SimRig`). The camera (absent unless the rig config names one) is lerobot's
OpenCV camera for `real` and a deterministic fake for `fake` and `sim`. Code above this module only sees
the drivers' interfaces. Other backends can be added with `register_backend`.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tasa_data.datasets.sidecar import CameraSpec
from tasa_data.drivers.allegro.driver import AllegroConfig
from tasa_data.drivers.dynamixel.driver import DynamixelLeaderConfig
from tasa_data.drivers.xela.driver import XelaConfig
from tasa_data.hand import DEFAULT_PROFILE, HandProfile
from tasa_data.recorders.board import SampleBoard, SlotSpec
from tasa_data.recorders.camera import CameraConfig
from tasa_data.recorders.sync import StreamSource

log = logging.getLogger(__name__)

DEVICES = ("leader", "allegro", "xela", "camera")
RIG_KINDS = ("real", "sim", "fake")


class RigError(RuntimeError):
    """The rig could not be built or started; the message names the device and what to check."""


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
class RigContext:
    """What the backends share while building one rig: the profile, the task, resources to clean up."""

    profile: HandProfile
    task: str
    condition: dict[str, Any]
    seed: int
    preset: str
    sim: Any = None  # the SimRig, when a device uses the sim backend
    fakes: dict[str, Any] = field(default_factory=dict)
    cleanup: list[Callable[[], None]] = field(default_factory=list)

    def get_sim(self) -> Any:
        if self.sim is None:
            SimRig = simrig_class()
            if SimRig is None:
                raise RigError(
                    "the sim backend needs tasa_data.sim.rig.SimRig, which is not importable: use --rig fake"
                )
            sim = SimRig(
                task=self.task, condition=self.condition, preset=self.preset, seed=self.seed, profile=self.profile
            )
            sim.start()
            self.sim = sim
            self.cleanup.append(sim.stop)
        return self.sim


def simrig_class() -> Any:
    """The simulated world's `SimRig` class, or None when the simulator is not installed."""
    for module in ("tasa_data.sim", "tasa_data.sim.rig"):
        try:
            mod = __import__(module, fromlist=["SimRig"])
        except ImportError:
            continue
        if hasattr(mod, "SimRig"):
            return mod.SimRig
    return None


Factory = Callable[[RigContext, Any], Any]
_BACKENDS: dict[str, dict[str, Factory]] = {d: {} for d in DEVICES}


def register_backend(device: str, name: str, factory: Factory) -> None:
    """Make `name` a backend of `device`; factory(context, driver_config) returns an unconnected driver."""
    if device not in _BACKENDS:
        raise ValueError(f"unknown device {device!r}; devices: {', '.join(DEVICES)}")
    _BACKENDS[device][name] = factory


def backends(device: str) -> tuple[str, ...]:
    return tuple(_BACKENDS[device])


# ----- real -----
def _leader_real(ctx: RigContext, cfg: DynamixelLeaderConfig):
    from tasa_data.drivers.dynamixel.driver import DynamixelLeader

    if not cfg.calibration_path:
        raise RigError(
            "the leader has no calibration: set devices.leader.config.calibration_path to the JSON from tasa-calibrate"
        )
    return DynamixelLeader(cfg, profile=ctx.profile)


def _allegro_real(ctx: RigContext, cfg: AllegroConfig):
    from tasa_data.drivers.allegro.process import make_allegro_hand

    return make_allegro_hand(cfg, profile=ctx.profile)  # the PD loop in its own process (pd_isolation)


def _xela_real(ctx: RigContext, cfg: XelaConfig):
    from tasa_data.drivers.xela.driver import XelaStream

    return XelaStream(cfg, profile=ctx.profile)


# ----- fake: the wire-level fakes on loopback, with a scripted operator on the leader -----
_channel_ids = itertools.count()
FAKE_ALLEGRO_WATCHDOG_S = 1.0


def fake_leader_calibration(profile: HandProfile, ids: tuple[int, ...]):
    """An identity leader calibration (leader angle = follower angle), for fake rigs."""
    from tasa_data.drivers.dynamixel.calibration import LeaderCalibration

    n = profile.n_joints
    return LeaderCalibration(
        id="fake-identity",
        signs=(1.0,) * n,
        offsets=(0.0,) * n,
        scales=(1.0,) * n,
        servo_ids=tuple(ids),
        joint_names=tuple(profile.joint_names),
    )


def scripted_operator(profile: HandProfile, seed: int = 0, amplitude: float = 0.25) -> Callable[[float], np.ndarray]:
    """Follower joint angles over time for a fake operator: slow sinusoids around the middle of each range."""
    rng = np.random.default_rng(seed)
    lo, hi = profile.joint_limits[:, 0], profile.joint_limits[:, 1]
    centre = (lo + hi) / 2
    freq = rng.uniform(0.1, 0.4, size=profile.n_joints)
    phase = rng.uniform(0, 2 * math.pi, size=profile.n_joints)
    amp = np.minimum(amplitude, (hi - lo) / 2 * 0.8)

    def q(t: float) -> np.ndarray:
        return centre + amp * np.sin(2 * math.pi * freq * t + phase)

    return q


def _leader_fake(ctx: RigContext, cfg: DynamixelLeaderConfig):
    from tasa_data.drivers.dynamixel.driver import DynamixelLeader
    from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain

    ids = cfg.resolved_ids(ctx.profile)
    chain = FakeDynamixelChain(ids, seed=ctx.seed)
    cal = fake_leader_calibration(ctx.profile, ids)
    motion = scripted_operator(ctx.profile, ctx.seed)
    chain.set_position_source(lambda t: [int(c) for c in cal.follower_to_counts(motion(t))])
    ctx.fakes["leader"] = chain
    leader = DynamixelLeader(cfg, serial=chain.serial(), profile=ctx.profile)
    leader.set_calibration(cal)
    return leader


def _allegro_fake(ctx: RigContext, cfg: AllegroConfig):
    import tempfile

    from tasa_data.drivers.allegro.can_link import INTERFACE, CanLinkBus
    from tasa_data.drivers.allegro.fake import SimulatedAllegro
    from tasa_data.drivers.allegro.process import make_allegro_hand

    channel = f"tasa-fake-{os.getpid()}-{next(_channel_ids)}"
    # The simulated hand listens on a CAN link (a socket), so the driver's PD loop runs in its own process as
    # with a real adapter.
    link_dir = tempfile.mkdtemp(prefix="tasa-fake-can-")
    hand_socket = os.path.join(link_dir, "hand.sock")
    link = CanLinkBus(hand_socket)
    fake = SimulatedAllegro(channel, handedness=ctx.profile.handedness, profile=ctx.profile, bus=link)
    fake.start()
    ctx.fakes["allegro"] = fake
    ctx.cleanup.append(lambda: os.rmdir(link_dir) if os.path.isdir(link_dir) else None)
    ctx.cleanup.append(link.shutdown)
    ctx.cleanup.append(fake.stop)
    cfg.interface, cfg.channel, cfg.bus_kwargs = INTERFACE, channel, {"peer": hand_socket}
    # The fake's 333 Hz stream is a Python thread: on a loaded machine it can pause for tens of ms, which the
    # real hand never does. A wider watchdog keeps fake rigs usable there; the real default stays 15 ms.
    cfg.watchdog_s = max(cfg.watchdog_s, FAKE_ALLEGRO_WATCHDOG_S)
    return make_allegro_hand(cfg, profile=ctx.profile)


def _xela_fake(ctx: RigContext, cfg: XelaConfig):
    from tasa_data.drivers.xela.driver import XelaStream
    from tasa_data.drivers.xela.fake import FakeXelaServer

    server = FakeXelaServer(layout="per_tip", rate_hz=100.0, profile=ctx.profile, seed=ctx.seed)
    server.start()
    ctx.fakes["xela"] = server
    ctx.cleanup.append(server.stop)
    cfg.url, cfg.fingertip_map = server.url, "per_tip"
    return XelaStream(cfg, profile=ctx.profile)


# ----- sim: the simulated world hands out the driver configs and seams -----
def _leader_sim(ctx: RigContext, cfg: DynamixelLeaderConfig):
    from tasa_data.drivers.dynamixel.driver import DynamixelLeader

    sim = ctx.get_sim()
    leader = DynamixelLeader(sim.leader_config(), serial=sim.leader_serial(), profile=ctx.profile)
    cal = getattr(sim, "leader_calibration", None)
    if leader.calibration is None and cal is not None:
        leader.set_calibration(cal() if callable(cal) else cal)
    return leader


def _allegro_sim(ctx: RigContext, cfg: AllegroConfig):
    from tasa_data.drivers.allegro.process import make_allegro_hand

    cfg = ctx.get_sim().allegro_config()
    cfg.watchdog_s = max(cfg.watchdog_s, FAKE_ALLEGRO_WATCHDOG_S)  # the simulated hand is a Python thread too
    return make_allegro_hand(cfg, profile=ctx.profile)


def _xela_sim(ctx: RigContext, cfg: XelaConfig):
    from tasa_data.drivers.xela.driver import XelaStream

    return XelaStream(ctx.get_sim().xela_config(), profile=ctx.profile)


# ----- camera: lerobot's OpenCV camera, or the deterministic fake for both fake and sim rigs -----
def _camera_real(ctx: RigContext, cfg: CameraConfig):
    from tasa_data.recorders.camera import OpenCVCameraAdapter

    return OpenCVCameraAdapter(cfg)


def _camera_fake(ctx: RigContext, cfg: CameraConfig):
    from tasa_data.recorders.camera import FakeCamera

    camera = FakeCamera(cfg)
    ctx.fakes["camera"] = camera
    return camera


for _dev, _real, _fake, _sim in (
    ("leader", _leader_real, _leader_fake, _leader_sim),
    ("allegro", _allegro_real, _allegro_fake, _allegro_sim),
    ("xela", _xela_real, _xela_fake, _xela_sim),
    ("camera", _camera_real, _camera_fake, _camera_fake),
):
    register_backend(_dev, "real", _real)
    register_backend(_dev, "fake", _fake)
    register_backend(_dev, "sim", _sim)


@dataclass
class StreamBounds:
    """How old each stream's latest sample may be at a tick (s) before it counts as stale."""

    follower: float = 0.05
    action: float = 0.05
    tactile: float = 0.1
    leader: float = 0.1
    # The camera's latest frame (rig config with a camera only); a 30 fps camera renews it every 33 ms.
    camera: float = 0.1


class Rig:
    """The connected devices of one recording session; `with Rig(...)` connects and disconnects them.

    Connect order: XELA, hand, leader (so the hand is under PD control before targets come); disconnect in
    reverse. `fakes` holds the fake devices (fault injection in tests); `sim` the simulated world, if any.
    """

    def __init__(
        self,
        config: RigConfig,
        profile: HandProfile = DEFAULT_PROFILE,
        task: str = "self_touch",
        condition: dict[str, Any] | None = None,
        seed: int = 0,
    ) -> None:
        self.config = config
        self.profile = profile
        self.ctx = RigContext(profile, task, dict(condition or {}), seed, config.sim_preset)
        self.leader: Any = None
        self.hand: Any = None
        self.xela: Any = None
        self.camera: Any = None
        self._connected: list[Any] = []
        # Every stream's latest sample in shared memory, for the tick process (see _open_board).
        self.board: SampleBoard | None = None
        self._listeners: list[tuple[Any, str, Callable]] = []

    @property
    def kind(self) -> str:
        """`real`, `sim` or `fake` for the sidecar (sim or fake if any device is)."""
        names = {self.config.leader.backend, self.config.allegro.backend, self.config.xela.backend}
        if self.config.camera is not None:
            names.add(self.config.camera.backend)
        for k in ("sim", "fake"):
            if k in names:
                return k
        return "real"

    @property
    def sim(self) -> Any:
        return self.ctx.sim

    @property
    def fakes(self) -> dict[str, Any]:
        return self.ctx.fakes

    def _build(self, device: str, spec: Any) -> Any:
        table = _BACKENDS[device]
        if spec.backend not in table:
            raise RigError(f"{device} backend {spec.backend!r} is unknown; choose one of {', '.join(table)}")
        return table[spec.backend](self.ctx, spec.config)

    def camera_specs(self) -> list[CameraSpec]:
        """The cameras this rig records (for the episode buffer and the dataset writer)."""
        return self.config.camera_specs()

    def connect(self) -> Rig:
        try:
            devices: list[tuple[str, Any]] = []
            if self.config.camera is not None:  # first: a camera that does not open fails before the hand moves
                try:
                    self.camera = self._build("camera", self.config.camera)
                except RigError:
                    raise
                except Exception as e:  # a bad camera config: name the section to fix
                    raise RigError(f"camera ({self.config.camera.backend}) could not be built: {e}") from e
                devices.append(("camera", self.camera))
            self.xela = self._build("xela", self.config.xela)
            self.hand = self._build("allegro", self.config.allegro)
            self.leader = self._build("leader", self.config.leader)
            devices += [("xela", self.xela), ("allegro", self.hand), ("leader", self.leader)]
            for name, dev in devices:
                try:
                    dev.connect()
                except Exception as e:
                    raise RigError(f"{name} ({getattr(self.config, name).backend}) did not connect: {e}") from e
                self._connected.append(dev)
            if self.leader.calibration is None:
                raise RigError("the leader has no calibration: set devices.leader.config.calibration_path")
            self._open_board()
        except BaseException:
            self.disconnect()
            raise
        return self

    def _open_board(self) -> None:
        """Publish each device's new samples, on the device's own thread, into a `SampleBoard`.

        The tick process reads the board (and the Allegro PD process's own state block) at each deadline, so
        the 10 Hz clock does not wait for this process. Devices without the listener hooks (a custom backend)
        leave the streams in-process only, and the session ticks on a thread instead.
        """
        profile = self.profile
        slots = [SlotSpec("leader", (profile.n_joints,)), SlotSpec("tactile", (profile.n_tactile,))]
        specs = self.camera_specs() if self.camera is not None else []
        slots += [SlotSpec(c.stream, (c.height, c.width, c.channels), "uint8") for c in specs]
        if not (
            hasattr(self.leader, "add_sample_listener")
            and hasattr(self.xela, "add_sample_listener")
            and (self.camera is None or hasattr(self.camera, "add_frame_listener"))
        ):
            return
        board = self.board = SampleBoard(slots)
        leader, n_tactile = self.leader, profile.n_tactile

        def on_leader(_sample: Any) -> None:
            r = leader.follower_targets()  # cached per sample: teleop's call for the same sample is free
            if r is not None:
                board.publish("leader", r[0], r[1])

        def on_tactile(sample: Any) -> None:
            board.publish("tactile", sample.values.reshape(n_tactile), sample.timestamp_ns)

        self._listen(self.leader, "sample", on_leader)
        self._listen(self.xela, "sample", on_tactile)
        for c in specs:
            stream = c.stream

            def on_frame(frame: Any, stream: str = stream, spec: CameraSpec = c) -> None:
                if not board.publish(stream, frame.image, frame.timestamp_ns) and board.rejected[stream] == 1:
                    log.error(
                        "camera %s gives frames of shape %s, not the configured (%d, %d, %d): they are not "
                        "recorded; set the camera's width and height to what it delivers",
                        spec.name,
                        getattr(frame.image, "shape", None),
                        spec.height,
                        spec.width,
                        spec.channels,
                    )

            self._listen(self.camera, "frame", on_frame)
        # Samples that arrived before the listeners did.
        on_leader(None)
        x = self.xela.latest()
        if x is not None:
            on_tactile(x)

    def _listen(self, device: Any, kind: str, fn: Callable) -> None:
        getattr(device, f"add_{kind}_listener")(fn)
        self._listeners.append((device, kind, fn))

    def _close_board(self) -> None:
        for device, kind, fn in reversed(self._listeners):
            with contextlib.suppress(Exception):
                getattr(device, f"remove_{kind}_listener")(fn)
        self._listeners.clear()
        board, self.board = self.board, None
        if board is not None:
            board.close()

    def disconnect(self) -> None:
        self._close_board()
        for dev in reversed(self._connected):
            with contextlib.suppress(Exception):
                dev.disconnect()
        self._connected.clear()
        for fn in reversed(self.ctx.cleanup):
            with contextlib.suppress(Exception):
                fn()
        self.ctx.cleanup.clear()

    def __enter__(self) -> Rig:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # ----- what the recorder reads -----
    def streams(self, bounds: StreamBounds | None = None) -> list[StreamSource]:
        """The synchronizer's streams, named as the dataset's timing columns (follower, tactile, action, leader)."""
        b = bounds or StreamBounds()
        profile, hand, xela, leader = self.profile, self.hand, self.xela, self.leader
        active = list(profile.active_joint_indices)
        n_tactile = profile.n_tactile

        def follower():
            s = hand.state()
            return None if s is None else (s.q[active].astype(np.float32), s.timestamp_ns)

        def action():
            t = hand.target()
            return None if t is None else (t[0][active].astype(np.float32), t[1])

        def tactile():
            s = xela.latest()
            return None if s is None else (s.values.reshape(n_tactile).astype(np.float32), s.timestamp_ns)

        def leader_targets():
            t = leader.follower_targets()
            return None if t is None else (np.asarray(t[0], dtype=np.float32), t[1])

        shm = self._tick_sources()
        streams = [
            StreamSource("follower", follower, b.follower, hand.error, shm.get("follower")),
            StreamSource("tactile", tactile, b.tactile, xela.error, shm.get("tactile")),
            StreamSource("action", action, b.action, hand.error, shm.get("action")),
            StreamSource("leader", leader_targets, b.leader, leader.error, shm.get("leader")),
        ]
        camera = self.camera
        if camera is not None:

            def camera_frame():
                # The frame by reference: the camera makes a new array per frame, so nothing is copied here.
                f = camera.latest()
                return None if f is None else (f.image, f.timestamp_ns)

            for spec in self.camera_specs():
                streams.append(StreamSource(spec.stream, camera_frame, b.camera, camera.error, shm.get(spec.stream)))
        return streams

    def _tick_sources(self) -> dict[str, dict[str, Any]]:
        """Where the tick process reads each stream: the board's slots, the Allegro PD process's state block."""
        board = self.board
        shared = getattr(self.hand, "shared_state", None)
        hand_block = shared() if callable(shared) else None
        if board is None or hand_block is None:
            return {}
        desc = board.describe()
        out: dict[str, dict[str, Any]] = {}
        for slot in board.slots:
            out[slot.name] = {
                "kind": "board",
                "board": desc,
                "slot": slot.name,
                "shape": list(slot.shape),
                "dtype": slot.dtype,
            }
        active = [int(i) for i in self.profile.active_joint_indices]
        for name, what in (("follower", "q"), ("action", "target")):
            out[name] = {
                "kind": "allegro",
                "allegro": hand_block,
                "field": what,
                "index": active,
                "shape": [len(active)],
                "dtype": "float32",
            }
        return out

    def wait_ready(self, timeout_s: float = 5.0, bounds: StreamBounds | None = None) -> None:
        """Wait until every stream has a fresh sample; raises RigError naming the silent ones."""
        streams = self.streams(bounds)
        deadline = time.monotonic() + timeout_s
        while True:
            now = time.monotonic_ns()
            missing = []
            for s in streams:
                err = s.error()
                if err is not None:
                    raise RigError(f"{s.name} stream failed: {err}")
                r = s.read()
                if r is None or now - r.timestamp_ns > s.max_age_s * 1e9:
                    missing.append(s.name)
            if not missing:
                return
            if time.monotonic() > deadline:
                raise RigError(
                    f"no fresh samples from {', '.join(missing)} after {timeout_s:g} s: check those devices "
                    "(connected, streaming, and for the leader a calibration)"
                )
            time.sleep(0.01)

    def calibration_id(self) -> str | None:
        cal = getattr(self.leader, "calibration", None)
        return None if cal is None else cal.id

    def health(self) -> dict[str, Any]:
        out = {}
        devices = [("leader", self.leader), ("allegro", self.hand), ("xela", self.xela)]
        if self.camera is not None:
            devices.append(("camera", self.camera))
        for name, dev in devices:
            try:
                out[name] = dev.health() if dev is not None else {}
            except Exception as e:  # a health snapshot must never stop the recorder
                out[name] = {"error": str(e)}
        return out
