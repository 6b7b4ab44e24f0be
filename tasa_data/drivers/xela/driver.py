"""XELA uSkin fingertip stream: a websocket client of XELA's server that keeps the latest tactile sample.

`XelaStream(config, profile)` connects to the server (ws://127.0.0.1:5000 by default), skips the
welcome message, parses each frame for the profile's fingertips through the fingertip map, and keeps
the latest sample with its server frame counter, server time and a local `time.monotonic_ns()`
receive time. The `xela-client` thread reconnects with backoff when the server goes away (the
sample's age grows meanwhile) and never dies on a bad frame: it rejects it and counts the reason.

Values are baseline-subtracted counts once a baseline is captured (`capture_baseline()`, fingers
free) or set (`set_baseline()`); the raw counts stay in every sample, so raw = values + baseline.

Sample listeners (`add_sample_listener`) are called on `xela-client` with each new sample, in order,
right after it is stored (e.g. to copy it into shared memory for a tick process). A listener that
raises is counted (`health()["listener_errors"]`, first message in `health()["listener_error"]`,
logged once) and never stops the client.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from websockets.exceptions import ConnectionClosed, PayloadTooBig, WebSocketException
from websockets.sync.client import ClientConnection, connect

from tasa_data.drivers.listeners import Listeners
from tasa_data.drivers.xela.config import (
    CONNECTION_LIMIT_FACTOR,
    XelaBaselineError,
    XelaConfig,
    XelaConfigError,
    XelaConnectionError,
    XelaError,
)
from tasa_data.drivers.xela.protocol import REJECT_REASONS, XelaFrame, XelaFrameError, parse_frame
from tasa_data.drivers.xela.taxel_map import PRESETS, FingertipMap, TipSource
from tasa_data.hand import DEFAULT_PROFILE, HandProfile

__all__ = [
    "CONNECTION_LIMIT_FACTOR",
    "PRESETS",
    "REJECT_REASONS",
    "FingertipMap",
    "TactileSample",
    "TipSource",
    "XelaBaselineError",
    "XelaConfig",
    "XelaConfigError",
    "XelaConnectionError",
    "XelaError",
    "XelaFrameError",
    "XelaStream",
    "parse_frame",
]

log = logging.getLogger(__name__)

# Frames kept for the rate estimate: enough for a few seconds at any XELA rate.
_RATE_WINDOW_S = 1.0
_RATE_HISTORY = 4096
# Seconds between repeated warnings of the same kind (a bad stream must not flood the log).
_WARN_EVERY_S = 5.0


@dataclass(frozen=True)
class TactileSample:
    """The latest tactile frame for the profile's fingertips.

    values: float32 (tips, taxels, 3), raw minus the baseline (raw itself while baseline_applied is False).
    raw: float32 (tips, taxels, 3) counts as the server sent them (or newtons when source is "calibrated").
    counter: the server's frame counter; server_time: its clock (s, NaN if absent);
    timestamp_ns: time.monotonic_ns() when the frame arrived here.
    """

    values: npt.NDArray[np.float32]
    raw: npt.NDArray[np.float32]
    baseline_applied: bool
    counter: int
    server_time: float
    timestamp_ns: int
    source: str


@dataclass
class _Counters:
    frames: int = 0
    dropped: int = 0
    counter_resets: int = 0
    control: int = 0
    reconnects: int = 0
    connect_failures: int = 0
    rejected: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REJECT_REASONS, 0))


class XelaStream:
    """A XELA websocket client with a background `xela-client` thread; see the module docstring."""

    def __init__(self, config: XelaConfig | None = None, profile: HandProfile = DEFAULT_PROFILE) -> None:
        self.config = config or XelaConfig()
        self.profile = profile
        self.fingertip_map = self.config.validate(profile)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ws: ClientConnection | None = None
        self._connected = False
        self._frame: XelaFrame | None = None
        self._frame_ns = 0
        self._baseline: npt.NDArray[np.float32] | None = None
        self._counters = _Counters()
        self._times: collections.deque[int] = collections.deque(maxlen=_RATE_HISTORY)
        self._first_ns = 0
        self._last_counter: int | None = None
        self._unknown_since_counter = 0  # rejected frames of unknown counter since the last known one
        # True from a (re)connect until its first counter: a gap across an outage is not frames dropped.
        self._new_connection = True
        self._capture: list[npt.NDArray[np.float32]] | None = None
        self._error: BaseException | None = None
        self._last_problem = ""
        self._warned: dict[str, float] = {}
        self._listeners = Listeners(lambda: f"XELA stream from {self.config.url}")

    # ----- lifecycle -----
    def connect(self, wait: bool = True) -> None:
        """Start the `xela-client` thread; with wait, block until the first valid frame (or raise)."""
        if self._thread is None or not self._thread.is_alive():
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="xela-client", daemon=True)
            self._thread.start()
        if not wait:
            return
        deadline = time.monotonic() + self.config.connect_timeout_s
        while time.monotonic() < deadline:
            if self.latest() is not None:
                return
            if self._error is not None:
                break
            time.sleep(0.01)
        problem = self._last_problem or "no data frames arrived"
        self.disconnect()
        raise XelaConnectionError(
            f"no usable XELA frames from {self.config.url} within {self.config.connect_timeout_s:g} s ({problem}):"
            " is xela_server running and serving this address, and does the fingertip map match its sensors?"
        )

    def disconnect(self) -> None:
        """Stop the client thread and close the connection (idempotent)."""
        self._stop.set()
        with self._lock:
            ws = self._ws
        if ws is not None:
            try:
                ws.close()
            except Exception:  # closing a broken connection must not stop the shutdown
                pass
        if self._thread is not None:
            self._thread.join(timeout=5)
            if self._thread.is_alive():
                log.warning("xela-client thread did not stop within 5 s")
            self._thread = None

    def __enter__(self) -> XelaStream:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    @property
    def connected(self) -> bool:
        """True while the websocket to the server is open (False while reconnecting and after disconnect())."""
        return self._connected

    def error(self) -> BaseException | None:
        """The fatal error that stopped the client thread, or None (bad frames and reconnects are not fatal)."""
        return self._error

    # ----- samples -----
    def latest(self) -> TactileSample | None:
        """The newest valid frame (baseline-subtracted if a baseline is set), or None before the first."""
        with self._lock:
            frame, t_ns, baseline = self._frame, self._frame_ns, self._baseline
        if frame is None:
            return None
        return self._sample_of(frame, t_ns, baseline)

    @staticmethod
    def _sample_of(frame: XelaFrame, t_ns: int, baseline: npt.NDArray[np.float32] | None) -> TactileSample:
        raw = frame.raw.copy()
        values = raw - baseline if baseline is not None else raw.copy()
        return TactileSample(
            values=values,
            raw=raw,
            baseline_applied=baseline is not None,
            counter=frame.counter,
            server_time=frame.server_time,
            timestamp_ns=t_ns,
            source=frame.source,
        )

    # ----- listeners -----
    def add_sample_listener(self, fn: Callable[[TactileSample], None]) -> None:
        """Call fn(sample) on xela-client right after each new valid frame is stored (the sample latest() gives).

        Listeners run in the order added and must be quick (they delay the next frame); one that raises is
        counted in health()["listener_errors"] and logged once, never stopping the client.
        """
        self._listeners.add(fn)

    def remove_sample_listener(self, fn: Callable[[TactileSample], None]) -> None:
        """Stop calling fn (its earliest registration); a no-op if it is not registered."""
        self._listeners.remove(fn)

    # ----- baseline -----
    @property
    def baseline(self) -> npt.NDArray[np.float32] | None:
        """The per-taxel baseline (tips, taxels, 3) float32 in use, or None."""
        with self._lock:
            return None if self._baseline is None else self._baseline.copy()

    def set_baseline(self, baseline: npt.ArrayLike | None) -> None:
        """Use a stored baseline (tips, taxels, 3), e.g. the one kept with a dataset; None clears it."""
        if baseline is None:
            with self._lock:
                self._baseline = None
            return
        arr = np.asarray(baseline, dtype=np.float32)
        if arr.size == self.profile.n_tactile and arr.shape != self.profile.tactile_shape:
            arr = arr.reshape(self.profile.tactile_shape)  # the flattened form datasets store
        if arr.shape != self.profile.tactile_shape or not np.isfinite(arr).all():
            raise XelaBaselineError(
                f"XELA baseline has shape {np.shape(baseline)} (expected {self.profile.tactile_shape} finite values):"
                " check that it was captured with the same hand profile"
            )
        with self._lock:
            self._baseline = arr.copy()

    def capture_baseline(self, duration_s: float | None = None) -> npt.NDArray[np.float32]:
        """Average the raw frames arriving over duration_s (config.baseline_s) and use it; fingers free.

        Blocks for the duration; raises XelaBaselineError if no valid frame arrived meanwhile.
        """
        duration = self.config.baseline_s if duration_s is None else float(duration_s)
        if not duration > 0:
            raise XelaBaselineError(f"baseline duration must be positive, got {duration_s!r}")
        frames: list[npt.NDArray[np.float32]] = []
        with self._lock:
            self._capture = frames
        try:
            self._stop.wait(duration)
        finally:
            with self._lock:
                self._capture = None
        if not frames:
            raise XelaBaselineError(
                f"no XELA frames from {self.config.url} during the {duration:g} s baseline"
                f" ({self._last_problem or 'stream silent'}): check the server and health()"
            )
        baseline = np.asarray(np.mean(np.stack(frames), axis=0, dtype=np.float64), dtype=np.float32)
        with self._lock:
            self._baseline = baseline
        log.info("XELA baseline captured from %d frames over %.1f s", len(frames), duration)
        return baseline.copy()

    # ----- health -----
    def health(self) -> dict[str, Any]:
        """Counters and freshness: frames, dropped (counter gaps), rejected by reason, reconnects, rate, age."""
        now = time.monotonic_ns()
        with self._lock:
            c = self._counters
            times = [t for t in self._times if t > now - int(_RATE_WINDOW_S * 1e9)]
            span_s = min(_RATE_WINDOW_S, (now - self._first_ns) / 1e9) if self._first_ns else 0.0
            age_s = (now - self._frame_ns) / 1e9 if self._frame is not None else None
            snap = {
                "url": self.config.url,
                "connected": self._connected,
                "frames_received": c.frames,
                "dropped": c.dropped,
                "rejected": dict(c.rejected),  # every reason of REJECT_REASONS, 0 until it happens
                "rejected_total": sum(c.rejected.values()),
                "reconnects": c.reconnects,
                "connect_failures": c.connect_failures,
                "counter_resets": c.counter_resets,
                "counter": None if self._frame is None else self._frame.counter,
                "rate_hz": len(times) / span_s if span_s > 0 else 0.0,
                "age_s": age_s,
                "stale": age_s is None or age_s > self.config.stale_after_s,
                "baseline_set": self._baseline is not None,
                "last_problem": self._last_problem,
                **self._listeners.health(),
            }
        return snap

    # ----- the xela-client thread -----
    def _warn(self, kind: str, message: str) -> None:
        self._last_problem = message
        now = time.monotonic()
        if now - self._warned.get(kind, -math.inf) >= _WARN_EVERY_S:
            self._warned[kind] = now
            log.warning("%s", message)

    def _run(self) -> None:
        try:
            self._loop()
        except Exception as e:  # a bug, not a stream problem: surface it through error()
            self._error = e
            log.exception("xela-client thread stopped")
        finally:
            self._connected = False

    def _loop(self) -> None:
        cfg = self.config
        delay = cfg.reconnect_min_s
        ever_connected = False
        while not self._stop.is_set():
            connected = False
            try:
                with connect(
                    cfg.url,
                    open_timeout=cfg.connect_timeout_s,
                    max_size=cfg.max_message_bytes * CONNECTION_LIMIT_FACTOR,
                    ping_interval=cfg.ping_interval_s or None,
                    ping_timeout=cfg.ping_interval_s or None,
                    close_timeout=1.0,
                    proxy=None,  # loopback and rig LANs: never route through an environment proxy
                ) as ws:
                    connected = True
                    with self._lock:
                        self._ws = ws
                        self._connected = True
                        self._new_connection = True
                        if ever_connected:
                            self._counters.reconnects += 1
                    ever_connected = True
                    delay = cfg.reconnect_min_s
                    try:
                        self._receive(ws)
                    finally:
                        with self._lock:
                            self._ws = None
                            self._connected = False
            except (OSError, TimeoutError, WebSocketException) as e:
                # Refused, unreachable, handshake failed or timed out: retried with backoff.
                if not connected:
                    with self._lock:
                        self._counters.connect_failures += 1
                    self._warn("connect", f"cannot connect to XELA server at {cfg.url}: {e}; retrying")
            if not self._stop.is_set():
                self._stop.wait(delay)
                if not connected:
                    delay = min(delay * 2, cfg.reconnect_max_s)

    def _receive(self, ws: ClientConnection) -> None:
        while not self._stop.is_set():
            try:
                message = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except ConnectionClosed as e:
                if isinstance(e.__cause__, PayloadTooBig) or (e.sent is not None and e.sent.code == 1009):
                    limit = self.config.max_message_bytes * CONNECTION_LIMIT_FACTOR
                    detail = (
                        f"a message exceeded {limit} bytes ({CONNECTION_LIMIT_FACTOR} x max_message_bytes="
                        f"{self.config.max_message_bytes}), so the connection was dropped"
                    )
                    self._reject("too_large", detail)
                if not self._stop.is_set():
                    self._warn("closed", f"XELA server at {self.config.url} closed the connection ({e}); reconnecting")
                return
            self._handle(message, time.monotonic_ns())

    def _reject(self, reason: str, detail: str, counter: int | None = None) -> None:
        with self._lock:
            self._counters.rejected[reason] += 1
            if counter is None:
                self._unknown_since_counter += 1
            else:
                self._note_counter(counter)
        self._warn(f"reject-{reason}", f"XELA server at {self.config.url}: frame rejected ({reason}): {detail}")

    def _note_counter(self, counter: int) -> None:
        # Called with self._lock held. A gap in the server's counter is frames we never saw.
        # After a reconnect the frames missed during the outage are unknowable from the counter (a restarted
        # server counts from 1 again, and may have passed the old count before we got back): no "dropped".
        last = self._last_counter
        if last is not None:
            gap = counter - last - 1
            if gap < 0:
                self._counters.counter_resets += 1  # server restarted or repeated itself
            elif not self._new_connection:
                self._counters.dropped += max(0, gap - self._unknown_since_counter)
        self._last_counter = counter
        self._unknown_since_counter = 0
        self._new_connection = False

    def _handle(self, message: str | bytes, t_ns: int) -> None:
        cfg = self.config
        try:
            frame = parse_frame(
                message,
                self.fingertip_map,
                self.profile,
                use_calibrated=cfg.use_calibrated,
                max_message_bytes=cfg.max_message_bytes,
                dropout_level=cfg.dropout_level,
                dropout_fraction=cfg.dropout_fraction,
            )
        except XelaFrameError as e:
            self._reject(e.reason, str(e), e.counter)
            return
        if frame is None:
            with self._lock:
                self._counters.control += 1
            return
        if cfg.use_calibrated and frame.source != "calibrated":
            self._warn("calibrated", f"XELA server at {cfg.url} sends no calibrated values; using raw counts")
        with self._lock:
            self._note_counter(frame.counter)
            self._frame = frame
            self._frame_ns = t_ns
            self._counters.frames += 1
            self._times.append(t_ns)
            if not self._first_ns:
                self._first_ns = t_ns
            if self._capture is not None:
                self._capture.append(frame.raw)
            baseline = self._baseline
        if self._listeners.fns:
            self._listeners.notify(self._sample_of(frame, t_ns, baseline))
