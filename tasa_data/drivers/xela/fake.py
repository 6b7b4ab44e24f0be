"""A fake XELA server on loopback: the welcome message, then 1.8-style JSON frames, with fault injection.

It speaks the wire protocol the real `xela_server` speaks (plain websocket, one JSON text per frame),
so the real `XelaStream` runs against it unchanged. Values come from `source(t_monotonic_s) -> raw
counts (tips, taxels, 3)` for the profile's fingertips (the simulated rig provides it); the default
source is a resting sensor: x, y near 32768, a per-taxel z baseline, small noise. In the whole-set layout
(`taxel_map.ALLEGRO_SET`) the fingertips sit where that fingertip map says, and the pads and palm rest.

Faults: `stall(seconds)` (no frames, connection kept), `disconnect_clients()`, and
`inject(kind, n)` for "malformed" (bad JSON), "wrong_count" (a taxel's values missing),
"counter_jump" (the counter skips n frames), "dropout" (all values near zero) and "oversized" (a valid
frame padded to `oversized_bytes`, 600 KiB by default: just over the client's default max_message_bytes).
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import Server, ServerConnection, serve

from tasa_data.drivers.xela.taxel_map import (
    ALLEGRO_SET,
    PER_TIP,
    PRESETS,
    FingertipMap,
    allegro_set_total_taxels,
    resolve_fingertip_map,
)
from tasa_data.hand import AXES, DEFAULT_PROFILE, HandProfile

log = logging.getLogger(__name__)
# websockets logs every connection at INFO; the fake's churn is not news (warnings still show).
_ws_log = logging.getLogger(__name__ + ".websockets")
_ws_log.setLevel(logging.WARNING)

LAYOUTS: tuple[str, ...] = PRESETS  # the fake serves each fingertip-map preset's layout
FAULTS: tuple[str, ...] = ("malformed", "wrong_count", "counter_jump", "dropout", "oversized")
REST_XY = 32768
VERSION = "1.8.0b_fake"
# An "oversized" frame's size: just over the client's default max_message_bytes (512 KiB).
OVERSIZED_BYTES = 600 * 1024
# Frames a client may fall behind before the oldest are lost (a stuck client, not a slow one).
CLIENT_QUEUE_FRAMES = 1000

Source = Callable[[float], npt.ArrayLike]


def resting_source(
    profile: HandProfile = DEFAULT_PROFILE, seed: int = 0, noise: float = 2.0
) -> Callable[[float], npt.NDArray[np.float64]]:
    """A free fingertip: x, y near 32768, z a per-taxel baseline in the tens of thousands, Gaussian noise."""
    rng = np.random.default_rng(seed)
    rest = resting_counts(profile.n_tips * profile.taxels_per_tip, seed).reshape(profile.tactile_shape)

    def source(t: float) -> npt.NDArray[np.float64]:
        return rest + rng.normal(0.0, noise, size=rest.shape)

    return source


def resting_counts(n_taxels: int, seed: int = 0) -> npt.NDArray[np.float64]:
    """Resting counts (n_taxels, 3): the value a free taxel reads, different per taxel."""
    rng = np.random.default_rng(seed + 1)
    rest = np.empty((n_taxels, len(AXES)), dtype=np.float64)
    rest[:, :2] = REST_XY + rng.integers(-300, 300, size=(n_taxels, 2))
    rest[:, 2] = rng.integers(20000, 45000, size=n_taxels)
    return rest


def _hex(counts: npt.NDArray[np.int64]) -> str:
    """The counts (0..0xFFFF) as the server's "data" field: 4 upper-case hex digits each, comma-separated."""
    return counts.astype(">u2").tobytes().hex(",", 2).upper()


class FakeXelaServer:
    """A XELA server on 127.0.0.1 (ephemeral port by default) streaming frames to every client."""

    def __init__(
        self,
        layout: str = PER_TIP,
        rate_hz: float = 100.0,
        source: Source | None = None,
        profile: HandProfile = DEFAULT_PROFILE,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        calibrated: bool = False,
        include_integer: bool = True,
        include_data: bool = True,
        seed: int = 0,
    ) -> None:
        if layout not in LAYOUTS:
            raise ValueError(f"unknown XELA layout {layout!r}; expected one of {LAYOUTS}")
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.layout = layout
        self.rate_hz = float(rate_hz)
        self.profile = profile
        self.host = host
        self.port = port
        self.calibrated = calibrated
        self.include_integer = include_integer
        self.include_data = include_data
        # Size (bytes) of a frame injected as "oversized"; a plain knob, change it at any time.
        self.oversized_bytes = OVERSIZED_BYTES
        self.source = source or resting_source(profile, seed)
        self.fingertip_map: FingertipMap = resolve_fingertip_map(layout, profile)
        n_sensor_taxels = allegro_set_total_taxels(profile) if layout == ALLEGRO_SET else profile.taxels_per_tip
        self._sensor_taxels = {key: n_sensor_taxels for key in self.fingertip_map.sensors}
        self._rest = {key: resting_counts(n, seed + i) for i, (key, n) in enumerate(self._sensor_taxels.items())}

        self.frames_sent = 0  # frames broadcast (each client sends what it can keep up with)
        self._counter = 0
        self._cond = threading.Condition()
        self._queues: list[collections.deque[str]] = []  # one per connected client
        self._faults: list[tuple[str, int]] = []
        self._stall_until = 0.0
        self._generation = 0  # bumped by disconnect_clients(): handlers of older generations hang up
        self._stop = threading.Event()
        self._server: Server | None = None
        self._threads: list[threading.Thread] = []

    # ----- lifecycle -----
    @property
    def url(self) -> str:
        """ws://host:port of the running server (the port is the real one when port=0 was asked)."""
        if self._server is None:
            raise RuntimeError("FakeXelaServer is not started")
        host, port = self._server.socket.getsockname()[:2]
        return f"ws://{host}:{port}"

    def start(self) -> FakeXelaServer:
        if self._server is not None:
            return self
        self._stop.clear()
        self._server = serve(
            self._handle, self.host, self.port, compression=None, ping_interval=None, close_timeout=1, logger=_ws_log
        )
        self._threads = [
            threading.Thread(target=self._server.serve_forever, name="xela-fake-accept", daemon=True),
            threading.Thread(target=self._stream, name="xela-fake-stream", daemon=True),
        ]
        for t in self._threads:
            t.start()
        log.debug("fake XELA server (%s) at %s", self.layout, self.url)
        return self

    def stop(self) -> None:
        if self._server is None:
            return
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._server.shutdown()
        for t in self._threads:
            t.join(timeout=5)
        self._server = None
        self._threads = []

    def __enter__(self) -> FakeXelaServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def n_clients(self) -> int:
        return 0 if self._server is None else len(self._server.connections)

    # ----- faults -----
    def stall(self, seconds: float) -> None:
        """Send nothing for `seconds` (connections stay open); returns at once."""
        with self._cond:
            self._stall_until = time.monotonic() + seconds

    def disconnect_clients(self) -> None:
        """Close every client connection now; the server keeps listening."""
        with self._cond:
            self._generation += 1
            self._cond.notify_all()

    def inject(self, kind: str, n: int = 1) -> None:
        """Fault the next n frames ("counter_jump": the counter skips n frames once)."""
        if kind not in FAULTS:
            raise ValueError(f"unknown XELA fault {kind!r}; expected one of {FAULTS}")
        with self._cond:
            self._faults.append((kind, int(n)))

    # ----- frames -----
    def build_frame(self, counter: int, t_mono: float, fault: str | None = None) -> str:
        """One 1.8-style frame text for the source's values at t_mono."""
        tips = np.asarray(self.source(t_mono), dtype=np.float64)
        if tips.shape != self.profile.tactile_shape:
            raise ValueError(f"XELA source returned shape {tips.shape}, expected {self.profile.tactile_shape}")
        now = time.time()
        frame: dict[str, Any] = {
            "message": counter,
            "time": round(now, 3),
            "sensors": len(self._sensor_taxels),
            "type": "routine",
            "version": VERSION,
        }
        for key, n_taxels in self._sensor_taxels.items():
            counts = self._rest[key].copy()
            for tip in self.fingertip_map.tips_of_sensor(key):
                counts[self.fingertip_map.taxel_index(tip)] = tips[tip]
            ints = np.clip(np.rint(counts), 0, 0xFFFF).astype(np.int64)
            if fault == "dropout":
                ints = np.zeros_like(ints)
                ints[::4] = 1
            flat: npt.NDArray[np.int64] = ints.reshape(-1)
            if fault == "wrong_count" and key == self.fingertip_map.sensors[0]:
                flat = flat[: -len(AXES)]  # one taxel short
            sensor: dict[str, Any] = {
                "time": round(now - 0.0003, 4),
                "sensor": key,
                "model": "uSCu",
                "taxels": n_taxels,
            }
            if self.include_data:
                sensor["data"] = _hex(flat)
            if self.include_integer:
                sensor["integer"] = flat.tolist()
            if self.calibrated:
                rest = self._rest[key].reshape(-1)[: flat.size]
                sensor["calibrated"] = np.round((flat - rest) * 1e-4, 5).tolist()
            sensor["temp"] = [308.0] * n_taxels
            frame[key] = sensor
        frame["sendtime"] = round(time.time(), 3)
        if fault == "oversized":
            frame["padding"] = ""
            pad = self.oversized_bytes - len(json.dumps(frame, separators=(",", ":")))
            frame["padding"] = "x" * max(pad, 0)
        text = json.dumps(frame, separators=(",", ":"))
        if fault == "malformed":
            text = text[: len(text) // 2]
        return text

    def _next_fault(self) -> str | None:
        # Called with self._cond held.
        while self._faults:
            kind, n = self._faults[0]
            if kind == "counter_jump":
                self._faults.pop(0)
                self._counter += n
                continue
            self._faults[0] = (kind, n - 1)
            if n - 1 <= 0:
                self._faults.pop(0)
            return kind
        return None

    def _stream(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_t:
                self._stop.wait(next_t - now)
                continue
            # Keep the schedule; after a long hiccup start afresh instead of bursting.
            next_t = max(next_t + period, now - period)
            with self._cond:
                if now < self._stall_until:
                    continue
                fault = self._next_fault()
                self._counter += 1
                counter = self._counter
            try:
                text = self.build_frame(counter, now, fault)
            except Exception:
                log.exception("fake XELA source failed; frame %d not sent", counter)
                continue
            with self._cond:
                for pending in self._queues:
                    pending.append(text)
                self.frames_sent += 1
                self._cond.notify_all()

    def _handle(self, ws: ServerConnection) -> None:
        # Each client has its own queue, so a slow client never makes the others miss frames.
        pending: collections.deque[str] = collections.deque(maxlen=CLIENT_QUEUE_FRAMES)
        with self._cond:
            generation = self._generation
            self._queues.append(pending)
        try:
            ws.send(json.dumps({"message": "Welcome"}))
            while True:
                with self._cond:
                    while not self._stop.is_set() and generation == self._generation and not pending:
                        self._cond.wait(0.5)
                    if self._stop.is_set() or generation != self._generation:
                        return
                    batch = list(pending)
                    pending.clear()
                for text in batch:
                    ws.send(text)
        except ConnectionClosed:
            return
        finally:
            with self._cond:
                self._queues.remove(pending)
