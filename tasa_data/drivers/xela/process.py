"""The XELA websocket client in a process of its own (`xela-reader`), out of reach of the caller's GIL.

`XelaStreamProcess(config, profile)` has `XelaStream`'s interface (connect, disconnect, latest, baselines,
health, error, connected); the `XelaStream` itself runs in `python -m tasa_data.drivers.reader_process`, and
every frame it receives goes straight into shared memory on its own thread: the whole sample into the proxy's
board, the baseline-subtracted values into any `SampleBoard` slot handed over with `publish_into(board, slot)`
(the recorder's tactile slot). See `drivers/reader_process.py` for the process's life cycle.

`fake=("package.module:factory", kwargs)` has the child build a fake XELA server first (fake rigs: the
server then shares no GIL with the caller either) and connect to its URL; `remote_fake()` reaches it.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import numpy.typing as npt

from tasa_data.drivers.board import SampleBoard, SlotSpec
from tasa_data.drivers.reader_process import READER_PRIORITY, ReaderHost, ReaderProcess, RemoteFake, resolve_factory
from tasa_data.drivers.xela.config import XelaConfig, XelaError
from tasa_data.drivers.xela.driver import TactileSample, XelaStream
from tasa_data.drivers.xela.protocol import SOURCES
from tasa_data.hand import DEFAULT_PROFILE, HandProfile

__all__ = ["XelaStreamProcess"]

log = logging.getLogger(__name__)

_SOURCES = SOURCES
# The sample slot: values, raw (n_tactile each), then counter, server_time, baseline_applied, source index.
_META = 4


def _sample_slot(profile: HandProfile) -> SlotSpec:
    return SlotSpec("sample", (2 * profile.n_tactile + _META,), "float64")


class _XelaHost(ReaderHost):
    """The child's side: an ordinary `XelaStream` whose listener writes each sample into shared memory."""

    def __init__(
        self,
        board: SampleBoard,
        config: XelaConfig,
        profile: HandProfile,
        wait: bool,
        fake: tuple[str, dict[str, Any]] | None,
    ) -> None:
        super().__init__(board)
        self.config, self.profile, self.wait, self.fake_spec = config, profile, wait, fake
        self.stream: XelaStream | None = None
        n = profile.n_tactile
        self._n = n
        self._packed = np.zeros(2 * n + _META, dtype=np.float64)

    def start(self) -> dict[str, Any]:
        if self.fake_spec is not None:
            factory, kwargs = self.fake_spec
            self.fake = resolve_factory(factory)(**kwargs)
            self.fake.start()
            self.config.url = self.fake.url
        stream = self.stream = XelaStream(self.config, profile=self.profile)
        stream.add_sample_listener(self._on_sample)
        stream.connect(wait=self.wait)
        return {"url": self.config.url}

    def _on_sample(self, s: TactileSample) -> None:
        n, p = self._n, self._packed
        values = s.values.reshape(n)
        p[:n] = values
        p[n : 2 * n] = s.raw.reshape(n)
        p[2 * n :] = (
            s.counter,
            s.server_time,
            float(s.baseline_applied),
            float(_SOURCES.index(s.source) if s.source in _SOURCES else -1),
        )
        self.board.publish("sample", p, s.timestamp_ns)
        self.publish(values, s.timestamp_ns)

    def _publish_latest(self) -> None:
        s = None if self.stream is None else self.stream.latest()
        if s is not None:
            self._on_sample(s)

    def stop(self) -> None:
        if self.stream is not None:
            self.stream.disconnect()
        if self.fake is not None:
            fake, self.fake = self.fake, None
            fake.stop()

    def error(self) -> BaseException | None:
        return None if self.stream is None else self.stream.error()

    def connected(self) -> bool:
        return self.stream is not None and self.stream.connected

    def _stream(self) -> XelaStream:
        if self.stream is None:
            raise XelaError("the XELA stream is not started")
        return self.stream

    def op_health(self) -> dict[str, Any]:
        return self._stream().health()

    def op_error(self) -> BaseException | None:
        return self.error()

    def op_capture_baseline(self, duration_s: float | None) -> npt.NDArray[np.float32]:
        baseline = self._stream().capture_baseline(duration_s)
        self._publish_latest()
        return baseline

    def op_set_baseline(self, baseline: Any) -> None:
        self._stream().set_baseline(baseline)
        self._publish_latest()  # latest() shows the new baseline at once, as in-process

    def op_baseline(self) -> npt.NDArray[np.float32] | None:
        return self._stream().baseline


class XelaStreamProcess:
    """`XelaStream` with its client in a process of its own; same interface (see the module docstring)."""

    def __init__(
        self,
        config: XelaConfig | None = None,
        profile: HandProfile = DEFAULT_PROFILE,
        fake: tuple[str, dict[str, Any]] | None = None,
        realtime_priority: int = READER_PRIORITY,
    ) -> None:
        self.config = config or XelaConfig()
        self.profile = profile
        # Validates the config here, as XelaStream does, and gives health() its keys before connect.
        self._local = XelaStream(self.config, profile=profile)
        self.fingertip_map = self._local.fingertip_map
        self._fake_spec = fake
        self._proc = ReaderProcess(
            "xela-reader", f"{__name__}:_XelaHost", [_sample_slot(profile)], self._where(), XelaError, realtime_priority
        )
        self._buf = np.zeros(2 * profile.n_tactile + _META, dtype=np.float64)
        self._connected = False
        self._error: BaseException | None = None
        self._last_health: dict[str, Any] | None = None
        self._last: TactileSample | None = None

    def _where(self) -> str:
        url = "a fake XELA server" if self._fake_spec is not None and self.config.url == XelaConfig.url else None
        return f"XELA stream from {url or self.config.url}"

    # ----- lifecycle -----
    def connect(self, wait: bool = True) -> None:
        """Start the reader process; with wait, return once it has a valid frame (else raise its error)."""
        if self._connected:
            return
        self._error, self._last = None, None
        self.spawn(wait)
        info = self._proc.ready(timeout_s=2 * self.config.connect_timeout_s)
        self.config.url = info["url"]
        self._proc.where = self._where()
        self._connected = True

    def spawn(self, wait: bool = True) -> None:
        """Start the reader process without waiting for it (connect() then waits): a rig starts its readers'
        interpreters side by side."""
        if not self._connected:
            self._proc.spawn((self.config, self.profile, wait, self._fake_spec))

    def disconnect(self) -> None:
        """Stop the reader process (idempotent); the last sample stays readable."""
        if not self._connected:
            self._proc.stop()  # spawned, never connected
            return
        self._last = self.latest()
        self._connected = False
        self._proc.stop()

    def __enter__(self) -> XelaStreamProcess:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    @property
    def reader_pid(self) -> int | None:
        """The reader process's pid while connected."""
        return self._proc.pid

    @property
    def connected(self) -> bool:
        return self._connected and self._proc.status()[1] and self._proc.exit_code() is None

    def remote_fake(self) -> RemoteFake:
        """The fake server the reader hosts (`fake=`), for fault injection."""
        return RemoteFake(self._proc, "fake XELA server")

    def publish_into(self, board: SampleBoard, slot: str) -> None:
        """Publish each new frame's baseline-subtracted values (n_tactile) into `board`'s `slot`, from the reader."""
        self._proc.publish_into(board, slot)

    def stop_publishing(self, slot: str) -> None:
        if self._connected and self._proc.exit_code() is None:
            self._proc.request("stop_publishing", slot)

    # ----- samples -----
    def latest(self) -> TactileSample | None:
        board = self._proc.board
        if board is None:
            return self._last
        n, buf = self.profile.n_tactile, self._buf
        ts = board.read_into("sample", buf)
        if ts == 0:
            return None
        shape = self.profile.tactile_shape
        return TactileSample(
            values=buf[:n].astype(np.float32).reshape(shape),
            raw=buf[n : 2 * n].astype(np.float32).reshape(shape),
            baseline_applied=bool(buf[2 * n + 2]),
            counter=int(buf[2 * n]),
            server_time=float(buf[2 * n + 1]),
            timestamp_ns=ts,
            source=_SOURCES[int(buf[2 * n + 3])] if buf[2 * n + 3] >= 0 else "",
        )

    def error(self) -> BaseException | None:
        """The client's fatal error, or the reader process's death (named); else None."""
        if self._error is None and self._connected:
            self._error = self._proc.failure()
        return self._error

    # ----- baseline -----
    @property
    def baseline(self) -> npt.NDArray[np.float32] | None:
        if not self._connected:
            return self._local.baseline
        result: npt.NDArray[np.float32] | None = self._proc.request("baseline")
        return result

    def set_baseline(self, baseline: npt.ArrayLike | None) -> None:
        self._local.set_baseline(baseline)  # validates here, and kept for the next connect
        if self._connected:
            self._proc.request("set_baseline", self._local.baseline)

    def capture_baseline(self, duration_s: float | None = None) -> npt.NDArray[np.float32]:
        duration = self.config.baseline_s if duration_s is None else float(duration_s)
        baseline: npt.NDArray[np.float32] = self._proc.request("capture_baseline", duration_s, timeout=duration + 10.0)
        self._local.set_baseline(baseline)
        return baseline

    # ----- health -----
    def health(self) -> dict[str, Any]:
        """The client's figures (from its process), plus reader_isolation and reader_pid; the same keys always."""
        out: dict[str, Any] | None = None
        if self._connected and self._proc.exit_code() is None:
            try:
                out = self._last_health = self._proc.request("health")
            except XelaError as e:
                out = {**(self._last_health or self._local.health()), "connected": False, "last_problem": str(e)}
        if out is None:
            out = {**(self._last_health or self._local.health()), "connected": False}
        out = dict(out)
        out["reader_isolation"] = "process"
        out["reader_pid"] = self.reader_pid
        err = self.error()
        out["error"] = None if err is None else str(err)  # XelaStream has no such key: error() says it
        return out
