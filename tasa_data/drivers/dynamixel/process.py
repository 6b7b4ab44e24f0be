"""The leader's sync-read loop in a process of its own (`leader-reader`), out of reach of the caller's GIL.

`DynamixelLeaderProcess(config, profile, serial_factory=None)` has `DynamixelLeader`'s interface (connect,
disconnect, latest, follower_targets, calibration, health, error, check); the `DynamixelLeader` itself runs
in `python -m tasa_data.drivers.reader_process` and opens the port there. Each good read goes into shared
memory on the child's reader thread: the sample and its calibrated follower targets into the proxy's board
(teleop reads them from there at the leader's rate), the targets also into any `SampleBoard` slot handed over
with `publish_into(board, slot)` (the recorder's leader slot). See `drivers/reader_process.py`.
`pass_fds` are file descriptors the factory needs in the child (the simulated world's shared counts).

The serial seam crosses the process boundary as a factory: `serial_factory=("package.module:name", kwargs)`
is called in the child and returns `(fake, serial)` (a fake chain and its serial object, for fake and
simulated rigs; `remote_fake()` reaches the fake); without it the child opens `config.port`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from tasa_data.drivers.board import SampleBoard, SlotSpec
from tasa_data.drivers.dynamixel.calibration import LeaderCalibration
from tasa_data.drivers.dynamixel.config import DynamixelLeaderConfig
from tasa_data.drivers.dynamixel.driver import DynamixelLeader, LeaderSample
from tasa_data.drivers.dynamixel.protocol import DynamixelError
from tasa_data.drivers.reader_process import READER_PRIORITY, ReaderHost, ReaderProcess, RemoteFake, resolve_factory
from tasa_data.hand import DEFAULT_PROFILE, HandProfile

__all__ = ["DynamixelLeaderProcess"]

log = logging.getLogger(__name__)


def _slots(n: int) -> list[SlotSpec]:
    # sample: angles (n), counts (n), seq; targets: calibrated follower targets (n)
    return [SlotSpec("sample", (2 * n + 1,), "float64"), SlotSpec("targets", (n,), "float64")]


class _LeaderHost(ReaderHost):
    """The child's side: an ordinary `DynamixelLeader` whose listener writes each read into shared memory."""

    def __init__(
        self,
        board: SampleBoard,
        config: DynamixelLeaderConfig,
        profile: HandProfile,
        calibration: LeaderCalibration | None,
        serial_factory: tuple[str, dict[str, Any]] | None,
    ) -> None:
        super().__init__(board)
        self.config, self.profile = config, profile
        self.calibration, self.serial_factory = calibration, serial_factory
        self.leader: DynamixelLeader | None = None
        self._packed = np.zeros(2 * len(config.resolved_ids(profile)) + 1, dtype=np.float64)

    def start(self) -> dict[str, Any]:
        serial = None
        if self.serial_factory is not None:
            factory, kwargs = self.serial_factory
            self.fake, serial = resolve_factory(factory)(**kwargs)
        leader = self.leader = DynamixelLeader(self.config, serial=serial, profile=self.profile)
        if self.calibration is not None:
            leader.set_calibration(self.calibration)
        leader.add_sample_listener(self._on_sample)
        leader.connect()
        return {
            "models": dict(leader.models),
            "latency_timer_ms": leader.latency_timer_ms,
            "latency_source": leader.latency_source,
            "port_name": leader.port_name,
        }

    def _on_sample(self, s: LeaderSample) -> None:
        n, p = len(s.angles), self._packed
        p[:n] = s.angles
        p[n : 2 * n] = s.counts
        p[2 * n] = s.seq
        self.board.publish("sample", p, s.timestamp_ns)
        leader = self.leader
        targets = None if leader is None else leader.follower_targets()
        if targets is not None:
            self.board.publish("targets", targets[0], targets[1])
            self.publish(targets[0], targets[1])

    def _publish_latest(self) -> None:
        s = None if self.leader is None else self.leader.latest()
        if s is not None:
            self._on_sample(s)

    def stop(self) -> None:
        if self.leader is not None:
            self.leader.disconnect()

    def error(self) -> BaseException | None:
        return None if self.leader is None else self.leader.error()

    def connected(self) -> bool:
        return self.leader is not None and self.leader.connected and self.leader.error() is None

    def _leader(self) -> DynamixelLeader:
        if self.leader is None:
            raise DynamixelError("the leader is not started")
        return self.leader

    def op_health(self) -> dict[str, Any]:
        return self._leader().health()

    def op_error(self) -> BaseException | None:
        return self.error()

    def op_set_calibration(self, calibration: LeaderCalibration | None) -> None:
        self._leader().set_calibration(calibration)
        self._publish_latest()  # targets under the new calibration at once


class DynamixelLeaderProcess:
    """`DynamixelLeader` with its sync-read loop in a process of its own; see the module docstring."""

    def __init__(
        self,
        config: DynamixelLeaderConfig,
        profile: HandProfile = DEFAULT_PROFILE,
        serial_factory: tuple[str, dict[str, Any]] | None = None,
        pass_fds: Sequence[int] = (),
        realtime_priority: int = READER_PRIORITY,
    ) -> None:
        self.config = config
        self._pass_fds = tuple(pass_fds)  # fds the serial factory needs in the child (a shared counts block)
        self.profile = profile
        # Validates the config and loads the calibration here, as DynamixelLeader does; health() keys before connect.
        self._local = DynamixelLeader(config, profile=profile)
        self.ids = self._local.ids
        self._serial_factory = serial_factory
        self.models: dict[int, int] = {}
        self.latency_timer_ms, self.latency_source = self._local.latency_timer_ms, self._local.latency_source
        self.port_name = config.port if serial_factory is None else f"{config.port} (serial from the rig)"
        n = len(self.ids)
        self._proc = ReaderProcess(
            "leader-reader", f"{__name__}:_LeaderHost", _slots(n), self._where(), DynamixelError, realtime_priority
        )
        self._sample_buf = np.zeros(2 * n + 1, dtype=np.float64)
        self._target_buf = np.zeros(n, dtype=np.float64)
        self._sample: LeaderSample | None = None
        self._targets: tuple[npt.NDArray[np.float64], int] | None = None
        self._connected = False
        self._error: BaseException | None = None
        self._last_health: dict[str, Any] | None = None
        self._spawned_with: LeaderCalibration | None = None

    def _where(self) -> str:
        return f"Dynamixel leader on {self.port_name}"

    # ----- lifecycle -----
    def connect(self) -> None:
        """Start the reader process: it opens the port, pings every servo and reads; returns once it reads."""
        if self._connected:
            return
        self._error, self._sample, self._targets = None, None, None
        timeout = 10.0 + self.config.connect_retries * len(self.ids) * 0.1
        self.spawn()
        info = self._proc.ready(timeout_s=timeout)
        self._connected = True
        if self.calibration is not self._spawned_with:
            self._proc.request("set_calibration", self.calibration)
        self.models = info["models"]
        self.latency_timer_ms, self.latency_source = info["latency_timer_ms"], info["latency_source"]

    def spawn(self) -> None:
        """Start the reader process without waiting for it (connect() then waits): a rig starts its readers'
        interpreters side by side. A calibration set after this reaches the reader at connect."""
        if not self._connected and not self._proc.running:
            self._spawned_with = self.calibration
            args = (self.config, self.profile, self.calibration, self._serial_factory)
            self._proc.spawn(args, extra_fds=self._pass_fds)

    def disconnect(self) -> None:
        """Stop the reader process; the last sample stays readable."""
        if not self._connected:
            self._proc.stop()  # spawned, never connected
            return
        self.latest()
        self.follower_targets()
        self._connected = False
        self._proc.stop()

    def __enter__(self) -> DynamixelLeaderProcess:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    @property
    def connected(self) -> bool:
        return self._connected and self._proc.exit_code() is None

    @property
    def reader_pid(self) -> int | None:
        """The reader process's pid while connected."""
        return self._proc.pid

    def remote_fake(self) -> RemoteFake:
        """The fake chain behind the serial factory, in the reader process (fault injection)."""
        return RemoteFake(self._proc, "fake Dynamixel chain")

    def publish_into(self, board: SampleBoard, slot: str) -> None:
        """Publish each read's follower targets (n_joints) into `board`'s `slot`, from the reader process."""
        self._proc.publish_into(board, slot)

    def stop_publishing(self, slot: str) -> None:
        if self._connected and self._proc.exit_code() is None:
            self._proc.request("stop_publishing", slot)

    def read_once(self) -> LeaderSample | None:
        raise DynamixelError("read_once() is not available with the reader in its own process: use latest()")

    # ----- outputs -----
    def latest(self) -> LeaderSample | None:
        board = self._proc.board
        if board is None:
            return self._sample
        buf = self._sample_buf
        ts = board.read_into("sample", buf)
        if ts == 0:
            return None
        cached = self._sample
        if cached is not None and cached.timestamp_ns == ts:
            return cached
        n = len(self.ids)
        angles, counts = buf[:n].copy(), buf[n : 2 * n].astype(np.int64)
        angles.setflags(write=False)
        counts.setflags(write=False)
        self._sample = LeaderSample(angles=angles, counts=counts, timestamp_ns=ts, seq=int(buf[2 * n]))
        return self._sample

    def follower_targets(self) -> tuple[npt.NDArray[np.float64], int] | None:
        """(follower targets rad, sample timestamp_ns) from the reader process's newest read, or None."""
        if self._local.calibration is None:
            return None
        board = self._proc.board
        if board is None:
            return self._targets
        ts = board.read_into("targets", self._target_buf)
        if ts == 0:
            return None
        cached = self._targets
        if cached is not None and cached[1] == ts:
            return cached
        q = self._target_buf.copy()
        q.setflags(write=False)
        self._targets = (q, ts)
        return self._targets

    def error(self) -> BaseException | None:
        """The reader's fatal error, or the reader process's death (named); else None."""
        if self._error is None and self._connected:
            self._error = self._proc.failure()
        return self._error

    def check(self) -> None:
        err = self.error()
        if err is not None:
            raise err

    @property
    def calibration(self) -> LeaderCalibration | None:
        return self._local.calibration

    def set_calibration(self, calibration: LeaderCalibration | None) -> None:
        self._local.set_calibration(calibration)  # validates here
        self._targets = None
        if self._connected:
            self._proc.request("set_calibration", calibration)

    def health(self) -> dict[str, Any]:
        """The reader's figures (from its process), plus reader_isolation and reader_pid; the same keys always."""
        out: dict[str, Any] | None = None
        if self._connected and self._proc.exit_code() is None:
            try:
                out = self._last_health = self._proc.request("health")
            except DynamixelError as e:
                out = {**(self._last_health or self._local.health()), "error": str(e)}
        if out is None:
            out = {**(self._last_health or self._local.health())}
        out = dict(out)
        out["connected"] = self.connected
        out["reading"] = bool(out.get("reading")) and self.connected
        out["reader_isolation"] = "process"
        out["reader_pid"] = self.reader_pid
        err = self.error()
        if err is not None:
            out["error"] = str(err)
        return out
