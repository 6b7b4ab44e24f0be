"""The rig: the connected devices of one session, each built by its named backend, and the streams they give.

`Rig(config)` builds the leader, the Allegro hand, the XELA sensors and the optional camera through the
backend registry (`backends.py`; the built-in `real`, `fake` and `sim` backends are in
`builtin_backends.py`), connects them, publishes their samples into a `SampleBoard` for the tick process,
and hands the recorder its `streams()`. Code above this module only sees the drivers' interfaces. The rig
config itself (`RigConfig`, `StreamBounds`) is in `rig_config.py`.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from tasa_data.datasets.sidecar import CameraSpec
from tasa_data.hand import DEFAULT_PROFILE, HandProfile
from tasa_data.recorders.backends import backends, build_device, register_backend
from tasa_data.recorders.board import SampleBoard, SlotSpec
from tasa_data.recorders.rig_config import (
    DEVICES,
    RIG_KINDS,
    AllegroDevice,
    CameraDevice,
    LeaderDevice,
    RigConfig,
    StreamBounds,
    XelaDevice,
)
from tasa_data.recorders.rig_context import RigContext, RigError, simrig_class
from tasa_data.recorders.sync import StreamSource

# The names this module held before the rig config and the backends got modules of their own, kept
# importable from here for code written against them.
__all__ = [
    "DEVICES",
    "RIG_KINDS",
    "AllegroDevice",
    "CameraDevice",
    "LeaderDevice",
    "Rig",
    "RigConfig",
    "RigError",
    "StreamBounds",
    "XelaDevice",
    "backends",
    "register_backend",
    "simrig_class",
]

log = logging.getLogger(__name__)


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
        self.ctx = RigContext(
            profile, task, dict(condition or {}), seed, config.sim_preset, reader_isolation=config.reader_isolation
        )
        self.leader: Any = None
        self.hand: Any = None
        self.xela: Any = None
        self.camera: Any = None
        self._connected: list[Any] = []
        # Every stream's latest sample in shared memory, for the tick process (see _open_board).
        self.board: SampleBoard | None = None
        self._listeners: list[tuple[Any, str, Callable]] = []
        self._published: list[tuple[Any, str]] = []  # (reader process, slot) publishing into the board
        self._spawned: list[Any] = []  # readers whose process was started, connected or not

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
        return build_device(device, self.ctx, spec)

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
            # Readers in processes of their own start their interpreters side by side; connect() waits for each.
            for name, dev in devices:
                spawn = getattr(dev, "spawn", None)
                if callable(spawn):
                    self._spawned.append(dev)
                    try:
                        spawn()
                    except Exception as e:
                        raise RigError(f"{name} ({getattr(self.config, name).backend}) did not start: {e}") from e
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
        """Publish each device's new samples, on the device's own thread or reader process, into a `SampleBoard`.

        The tick process reads the board (and the Allegro PD process's own state block) at each deadline, so
        the 10 Hz clock does not wait for this process. Devices without the listener hooks (a custom backend)
        leave the streams in-process only, and the session ticks on a thread instead.
        """
        profile = self.profile
        slots = [SlotSpec("leader", (profile.n_joints,)), SlotSpec("tactile", (profile.n_tactile,))]
        specs = self.camera_specs() if self.camera is not None else []
        slots += [SlotSpec(c.stream, (c.height, c.width, c.channels), "uint8") for c in specs]

        def publishes(device: Any) -> bool:
            return hasattr(device, "publish_into") or hasattr(device, "add_sample_listener")

        if not (
            publishes(self.leader)
            and publishes(self.xela)
            and (self.camera is None or publishes(self.camera) or hasattr(self.camera, "add_frame_listener"))
        ):
            return
        board = self.board = SampleBoard(slots)
        leader, xela, n_tactile = self.leader, self.xela, profile.n_tactile

        def on_leader(_sample: Any) -> None:
            r = leader.follower_targets()  # cached per sample: teleop's call for the same sample is free
            if r is not None:
                board.publish("leader", r[0], r[1])

        def on_tactile(sample: Any) -> None:
            board.publish("tactile", sample.values.reshape(n_tactile), sample.timestamp_ns)

        # A reader in its own process publishes from there (it also publishes its newest sample at once);
        # an in-process driver from its thread, through a listener.
        if hasattr(leader, "publish_into"):
            leader.publish_into(board, "leader")
            self._published.append((leader, "leader"))
        else:
            self._listen(leader, "sample", on_leader)
            on_leader(None)  # a sample that arrived before the listener did
        if hasattr(xela, "publish_into"):
            xela.publish_into(board, "tactile")
            self._published.append((xela, "tactile"))
        else:
            self._listen(xela, "sample", on_tactile)
            x = xela.latest()
            if x is not None:
                on_tactile(x)
        for c in specs:
            stream = c.stream
            if hasattr(self.camera, "publish_into"):  # read in its own process: it checks the frame size there
                self.camera.publish_into(board, stream)
                self._published.append((self.camera, stream))
                continue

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

    def _listen(self, device: Any, kind: str, fn: Callable) -> None:
        getattr(device, f"add_{kind}_listener")(fn)
        self._listeners.append((device, kind, fn))

    def _close_board(self) -> None:
        for device, kind, fn in reversed(self._listeners):
            with contextlib.suppress(Exception):
                getattr(device, f"remove_{kind}_listener")(fn)
        self._listeners.clear()
        for device, slot in reversed(self._published):
            with contextlib.suppress(Exception):
                device.stop_publishing(slot)
        self._published.clear()
        board, self.board = self.board, None
        if board is not None:
            board.close()

    def disconnect(self) -> None:
        self._close_board()
        for dev in reversed(self._connected):
            with contextlib.suppress(Exception):
                dev.disconnect()
        for dev in self._spawned:  # started but never connected (another device failed first): stop them too
            if dev not in self._connected:
                with contextlib.suppress(Exception):
                    dev.disconnect()
        self._connected.clear()
        self._spawned.clear()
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
