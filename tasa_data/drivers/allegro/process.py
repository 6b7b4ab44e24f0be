"""The Allegro PD loop in a process of its own, so no thread of the recorder can hold the GIL the loop needs.

In one Python process every thread shares one GIL: a recorder thread busy with numpy, Rerun or parquet
delays the 333 Hz loop each time it must take the GIL back (after every CAN send and receive). With
`AllegroConfig.pd_isolation` "process" (the default for real CAN interfaces) the `AllegroHand` runs in a
child process (`allegro-pd-process`) that opens the bus itself, and the driver object the caller holds is
an `AllegroHandProcess`: the same interface, with

- targets and the latest state exchanged through shared memory (a sequence-numbered block each way: the
  PD loop never waits for the caller, the caller never waits for the loop);
- health, info, gains and errors over a pipe (not on the real-time path);
- the hand turned off by the child when the caller disconnects, exits or dies (it watches its parent), and
  an error from `error()` when the child itself dies.

`make_allegro_hand(config, bus, profile)` picks the class from `config.pd_isolation`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from multiprocessing.connection import Connection
from typing import Any

import can

from tasa_data.drivers.allegro import config as _config
from tasa_data.drivers.allegro import protocol as _protocol
from tasa_data.drivers.allegro.config import (
    IN_PROCESS_INTERFACES,
    AllegroBusError,
    AllegroConfig,
    AllegroConfigError,
    AllegroConnectError,
)
from tasa_data.drivers.allegro.driver import AllegroHand, Desired, Snapshot
from tasa_data.drivers.allegro.protocol import AllegroError
from tasa_data.drivers.allegro.shm import (
    _PWM,
    _Q,
    _QD,
    _ST_CYCLE,
    _ST_SEQ,
    _ST_T,
    _STATUS,
    _TGT,
    _TGT_SEQ,
    _TGT_T,
    _TIF,
    SharedStateView,
    _Block,
    remove_stale_blocks,
)
from tasa_data.hand import DEFAULT_PROFILE, HandProfile

__all__ = ["AllegroHandProcess", "SharedStateView", "make_allegro_hand", "resolve_isolation"]

log = logging.getLogger(__name__)

# Time for the child to start (a fresh interpreter imports numpy and python-can) before the hand's own timeouts.
_SPAWN_TIMEOUT_S = 30.0
_REQUEST_TIMEOUT_S = 5.0
_POLL_S = 0.02


def resolve_isolation(config: AllegroConfig, bus: can.BusABC | None = None) -> str:
    """ "process" or "thread" for this config; raises AllegroConfigError when "process" cannot work."""
    want = config.pd_isolation
    in_process = config.interface in IN_PROCESS_INTERFACES
    if want == "process":
        if bus is not None:
            raise AllegroConfigError(
                "Allegro pd_isolation 'process' opens the CAN bus in the PD process: pass no bus object, "
                "or use pd_isolation 'thread'"
            )
        if in_process:
            raise AllegroConfigError(
                f"Allegro pd_isolation 'process' cannot reach a {config.interface!r} bus (it exists only inside "
                "one process): use pd_isolation 'thread' or 'auto'"
            )
        return "process"
    if want == "thread" or bus is not None or in_process:
        return "thread"
    return "process"


def make_allegro_hand(
    config: AllegroConfig, bus: can.BusABC | None = None, profile: HandProfile = DEFAULT_PROFILE
) -> AllegroHand:
    """The driver for this config: `AllegroHandProcess` or the in-process `AllegroHand` (see pd_isolation)."""
    if resolve_isolation(config, bus) == "process":
        return AllegroHandProcess(config, profile=profile)
    return AllegroHand(config, bus=bus, profile=profile)


# The typed errors a PD process reports by class name over the pipe, rebuilt on the caller's side.
_ERRORS: dict[str, type[AllegroError]] = {
    name: cls
    for module in (_protocol, _config)
    for name, cls in vars(module).items()
    if isinstance(cls, type) and issubclass(cls, AllegroError)
}


def _error_from(name: str, message: str) -> AllegroError:
    cls = _ERRORS.get(name)
    if cls is not None:
        with contextlib.suppress(Exception):
            return cls(message)
    return AllegroError(message)


# ----------------------------------------------------------------------------------------------------------
# the child: an AllegroHand whose target comes from, and whose state goes to, the shared block
# ----------------------------------------------------------------------------------------------------------


class _SharedHand(AllegroHand):
    """The PD process's driver: reads the caller's target and publishes every cycle's state, lock-free."""

    def __init__(self, config: AllegroConfig, profile: HandProfile, block: _Block) -> None:
        self._block = block
        self._tgt_seen = 0
        self._tgt_cache: Desired | None = None
        self._snap_local: Snapshot | None = None
        super().__init__(config, bus=None, profile=profile)

    @property
    def _desired(self) -> Desired | None:
        ints = self._block.ints
        seq = int(ints[_TGT_SEQ])
        if seq == self._tgt_seen or seq & 1:  # unchanged, or the caller is writing it right now
            return self._tgt_cache
        values = tuple(self._block.vec[_TGT].tolist())
        t_ns = int(ints[_TGT_T])
        if int(ints[_TGT_SEQ]) != seq:  # overwritten while read: keep the previous one for this cycle
            return self._tgt_cache
        self._tgt_seen = seq
        self._tgt_cache = (values, t_ns)
        return self._tgt_cache

    @_desired.setter
    def _desired(self, value: Desired | None) -> None:
        self._tgt_cache = value

    @property
    def _snapshot(self) -> Snapshot | None:
        return self._snap_local

    @_snapshot.setter
    def _snapshot(self, snap: Snapshot | None) -> None:
        self._snap_local = snap
        if snap is None:
            return
        q, qd, pwm, t_ns, cycle, tgt = snap
        b = self._block
        ints, vec = b.ints, b.vec
        ints[_ST_SEQ] += 1  # odd: being written
        vec[_Q][:] = q
        vec[_QD][:] = qd
        vec[_PWM][:] = pwm
        vec[_TIF][:] = tgt
        ints[_ST_T] = t_ns
        ints[_ST_CYCLE] = cycle
        ints[_ST_SEQ] += 1

    def _fail(self, err: AllegroError) -> None:
        # Flag the error before the torque-off frames go out: a caller that sees the hand go off then
        # always finds the reason in error().
        self._block.ints[_STATUS] = 1
        super()._fail(err)


def _child_main(conn: Connection) -> None:
    """Entry point of the PD process: connect the hand, serve the pipe, turn the hand off when told or orphaned."""
    config, profile, block_fd, parent_pid, log_level = conn.recv()
    logging.basicConfig(level=log_level, format="%(asctime)s %(levelname)s [allegro-pd-process] %(message)s")
    # Ctrl-C reaches the whole foreground process group: the caller decides when the hand stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    # The caller unlinked the block's file when it made it; the block reaches this process as an inherited fd.
    block = _Block("", len(profile.all_joint_names), fd=block_fd)
    os.close(block_fd)  # the mapping keeps the memory
    hand = _SharedHand(config, profile, block)
    try:
        hand.connect()
    except BaseException as e:
        with contextlib.suppress(Exception):
            conn.send(("failed", type(e).__name__, str(e)))
        block.close()
        return
    try:
        conn.send(("ready", hand.info()))
        while not stop.is_set():
            if conn.poll(_POLL_S):
                try:
                    req = conn.recv()
                except (EOFError, OSError):
                    break  # the caller is gone
                if req[0] == "stop":
                    hand.disconnect()
                    conn.send(("ok", None))
                    break
                conn.send(_serve(hand, req))
            if os.getppid() != parent_pid:
                log.error("the process driving the Allegro hand exited: turning the hand off")
                break
    except (EOFError, OSError):
        pass
    finally:
        hand.disconnect()
        block.close()


def _serve(hand: _SharedHand, req: tuple[Any, ...]) -> tuple[Any, ...]:
    op = req[0]
    try:
        if op == "health":
            return ("ok", hand.health())
        if op == "info":
            return ("ok", hand.info())
        if op == "request_info":
            hand.request_info()
            return ("ok", None)
        if op == "gains":
            hand.set_gains(kp=req[1], kd=req[2])
            return ("ok", None)
        if op == "error":
            err = hand.error()
            return ("ok", None if err is None else (type(err).__name__, str(err)))
        return ("failed", "AllegroError", f"unknown request {op!r}")
    except Exception as e:
        return ("failed", type(e).__name__, str(e))


# ----------------------------------------------------------------------------------------------------------
# the caller's side
# ----------------------------------------------------------------------------------------------------------


class AllegroHandProcess(AllegroHand):
    """An `AllegroHand` whose PD loop runs in its own process (`allegro-pd-process`); same interface."""

    def __init__(self, config: AllegroConfig, profile: HandProfile = DEFAULT_PROFILE) -> None:
        self._block: _Block | None = None
        self._write_lock = threading.Lock()
        self._req_lock = threading.Lock()
        self._snap_cache: Snapshot | None = None
        self._snap_seen = 0
        self._desired_local: Desired | None = None
        super().__init__(config, bus=None, profile=profile)
        self._proc: subprocess.Popen[bytes] | None = None
        self._conn: Connection | None = None
        self._remote_error: AllegroError | None = None
        self._info_cache: dict[str, Any] = super().info()

    # ----- shared block: targets out, state in -----
    @property
    def _desired(self) -> Desired | None:
        return self._desired_local

    @_desired.setter
    def _desired(self, value: Desired | None) -> None:
        self._desired_local = value
        b = self._block
        if value is None or b is None:
            return
        with self._write_lock:  # two caller threads must not interleave their writes
            b.ints[_TGT_SEQ] += 1
            b.vec[_TGT][:] = value[0]
            b.ints[_TGT_T] = value[1]
            b.ints[_TGT_SEQ] += 1

    @property
    def _snapshot(self) -> Snapshot | None:
        b = self._block
        if b is None:
            return self._snap_cache
        ints, vec = b.ints, b.vec
        for _ in range(4):
            seq = int(ints[_ST_SEQ])
            if seq == self._snap_seen or seq == 0:
                return self._snap_cache
            if seq & 1:
                time.sleep(0)
                continue
            snap = (
                vec[_Q].copy(),
                vec[_QD].copy(),
                vec[_PWM].copy(),
                int(ints[_ST_T]),
                int(ints[_ST_CYCLE]),
                vec[_TIF].copy(),
            )
            if int(ints[_ST_SEQ]) == seq:
                self._snap_seen = seq
                self._snap_cache = snap
                return snap
        return self._snap_cache

    @_snapshot.setter
    def _snapshot(self, value: Snapshot | None) -> None:
        self._snap_cache = value

    def shared_state(self) -> dict[str, int] | None:
        """How another process reads this hand's latest state (`SharedStateView`, started with this `fd` in its
        `pass_fds`); None while disconnected."""
        b = self._block
        return None if b is None or b.fd is None else {"fd": b.fd, "n": b.n}

    # ----- lifecycle -----
    def connect(self) -> None:
        """Start the PD process, which runs the whole start-up sequence; returns when the loop answers frames."""
        if self._connected:
            return
        n = len(self.profile.all_joint_names)
        remove_stale_blocks()  # left by an earlier version killed with SIGKILL
        self._block = _Block(_Block.new_path(), n, create=True)
        block_fd = self._block.fd
        if block_fd is None:  # a created block always keeps its fd
            raise AllegroConnectError("the Allegro PD process's shared block has no file descriptor")
        self._snap_seen, self._snap_cache, self._remote_error = 0, None, None
        child_cfg = dataclasses.replace(self.config, pd_isolation="thread")
        mine, theirs = socket.socketpair()
        try:
            # A fresh interpreter (not multiprocessing's spawn, which re-imports the caller's __main__).
            self._proc = subprocess.Popen(
                [sys.executable, "-m", __name__, str(theirs.fileno())],
                pass_fds=(theirs.fileno(), block_fd),
                stdin=subprocess.DEVNULL,
            )
            theirs.close()
            self._conn = Connection(mine.detach())
            level = logging.getLogger().getEffectiveLevel()
            self._conn.send((child_cfg, self.profile, block_fd, os.getpid(), level))
            timeout = _SPAWN_TIMEOUT_S + 4 * self.config.connect_timeout_s
            if not self._conn.poll(timeout):
                raise AllegroConnectError(
                    f"the Allegro PD process for {self._where} did not finish start-up within {timeout:.0f} s: "
                    "check the CAN adapter and the hand's power"
                )
            try:
                reply = self._conn.recv()
            except (EOFError, OSError):
                raise AllegroConnectError(
                    f"the Allegro PD process for {self._where} exited during start-up (exit code "
                    f"{self._proc.poll()}): see its log above"
                ) from None
            if reply[0] != "ready":
                raise _error_from(reply[1], reply[2])
            self._info_cache = {**super().info(), **reply[1]}
            self._serial = self._info_cache.get("serial")
        except BaseException:
            with contextlib.suppress(OSError):
                theirs.close()
            self._teardown()
            raise
        self._connected = True
        self._started_ns = time.monotonic_ns()
        self._register_atexit()
        # Return, as the in-process driver does, once the loop has answered a set of position frames.
        deadline = time.monotonic() + self.config.connect_timeout_s
        while self._snapshot is None and time.monotonic() < deadline:
            time.sleep(0.002)

    def disconnect(self) -> None:
        """Tell the PD process to run the shut-down sequence (SET_PERIOD 0, SYSTEM_OFF) and wait for it."""
        if not self._connected:
            return
        self._connected = False
        try:
            self._request(("stop",), timeout=5.0)
        except AllegroError as e:
            log.error("Allegro PD process on %s did not confirm the shut-down (%s)", self._where, e)
        self._teardown()
        self._unregister_atexit()
        log.info("Allegro hand on %s: PD process stopped", self._where)

    def _teardown(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None:
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                log.error("Allegro PD process did not exit within 5 s: terminating it (the hand may still be on)")
                proc.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=2.0)
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._block is not None:
            # Keep the last state readable after the mapping is gone.
            self._snap_cache = self._snapshot
            self._block.close(unlink=True)
            self._block = None

    # ----- the pipe -----
    def _request(self, req: tuple[Any, ...], timeout: float = _REQUEST_TIMEOUT_S) -> Any:
        with self._req_lock:
            conn, proc = self._conn, self._proc
            if conn is None or proc is None:
                raise AllegroError(f"Allegro hand on {self._where} is not connected")
            try:
                conn.send(req)
                if not conn.poll(timeout):
                    raise AllegroError(f"Allegro PD process on {self._where} did not answer {req[0]!r} in {timeout} s")
                reply = conn.recv()
            except (EOFError, OSError, BrokenPipeError):
                raise AllegroBusError(
                    f"the Allegro PD process for {self._where} is gone (exit code {proc.poll()}): "
                    "the hand may be off; check its log"
                ) from None
        if reply[0] != "ok":
            raise _error_from(reply[1], reply[2])
        return reply[1]

    @property
    def pd_pid(self) -> int | None:
        """The PD process's pid while connected."""
        return None if self._proc is None else self._proc.pid

    # ----- the interface, served by the PD process -----
    def error(self) -> AllegroError | None:
        """The PD loop's fatal error (watchdog, bus), or the PD process's own death; else None."""
        if self._remote_error is not None:
            return self._remote_error
        b, proc = self._block, self._proc
        if b is not None and b.ints[_STATUS]:
            try:
                found = self._request(("error",))
            except AllegroError as e:
                found = (type(e).__name__, str(e))
            if found is not None:
                self._remote_error = _error_from(*found)
        elif self._connected and proc is not None and proc.poll() is not None:
            self._remote_error = AllegroBusError(
                f"the Allegro PD process for {self._where} died (exit code {proc.returncode}): the hand gets no "
                "torque commands and its watchdog state is unknown; power-cycle it if it stays on"
            )
        return self._remote_error

    def set_gains(self, kp: float | Sequence[float] | None = None, kd: float | Sequence[float] | None = None) -> None:
        super().set_gains(kp, kd)  # validates here
        if self._connected:
            kp_all, kd_all = self._gains
            self._request(("gains", list(kp_all), list(kd_all)))

    def request_info(self) -> None:
        if self._connected:
            self._request(("request_info",))

    def info(self) -> dict[str, Any]:
        if self._connected:
            with contextlib.suppress(AllegroError):
                self._info_cache = {**self._info_cache, **self._request(("info",))}
        return dict(self._info_cache)

    def health(self) -> dict[str, Any]:
        """The PD loop's figures (from its process), plus pd_isolation and the PD process's pid.

        The same keys as `AllegroHand.health()` at all times: while disconnected (or when the PD process does
        not answer) the loop's own figures read as a hand with no cycles.
        """
        out: dict[str, Any] | None = None
        if self._connected:
            try:
                out = self._request(("health",))
            except AllegroError as e:
                out = {**super().health(), "connected": False, "error": str(e)}
        if out is None:
            out = super().health()
        out["targets_clipped"] = self._targets_clipped
        out["pd_isolation"] = "process"
        out["pd_pid"] = self.pd_pid
        err = self.error()
        if err is not None and not out.get("error"):
            out["error"] = str(err)
        return out


if __name__ == "__main__":  # the PD process: `python -m tasa_data.drivers.allegro.process FD`
    _child_main(Connection(int(sys.argv[1])))
