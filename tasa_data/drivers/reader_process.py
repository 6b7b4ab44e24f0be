"""A device reader in a process of its own, so no thread of the recorder can hold the GIL its reads need.

The Allegro PD loop (`allegro/process.py`) and the recorder's clock already run apart; this module does the same
for the readers that only read: the XELA websocket client (`xela/process.py`) and the leader's sync-read loop
(`dynamixel/process.py`). Each device gets one child interpreter (`python -m tasa_data.drivers.reader_process`)
that runs the device's ordinary driver, and the caller holds a proxy with the driver's interface:

- every new sample goes, on the child's reader thread, into shared memory: the proxy's own `SampleBoard` (the
  whole sample, for `latest()`) and any board the caller hands over with `publish_into(board, slot)` (the
  recorder's tick board: the tick process reads the slot at each deadline);
- a status slot says at once when the driver met a fatal error (the proxy then asks for it over the pipe) and
  whether the link is up; health, baselines, calibrations, errors and the fake's knobs go over the pipe (not on
  the real-time path);
- the child turns its device off and exits when the caller disconnects, exits or dies (it watches its parent,
  as the PD process does), and a dead child is an error from `error()` that names the device;
- the child runs under SCHED_FIFO priority 30 where permitted (`READER_PRIORITY`: below the PD loop's 50 and the
  tick's 40), so a busy host delays a read by no more than its own scheduling floor; a child that stands in for
  hardware (the sim world, the fake rig's hand) runs at 25 (`SIM_DEVICE_PRIORITY`), below the readers; and each
  child hands the GIL over within 1 ms (`READER_SWITCH_INTERVAL_S`), not Python's 5 ms.

A device module supplies the child's side as a host class (`start()`, `stop()`, `publish_into()`, its requests)
and names it by "module:Class"; the host is imported in the child only.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from multiprocessing.reduction import recv_handle, send_handle
from typing import Any

import numpy as np
import numpy.typing as npt

from tasa_data.drivers.board import SampleBoard, SlotSpec
from tasa_data.drivers.errors import DriverError

__all__ = [
    "READER_PRIORITY",
    "SIM_DEVICE_PRIORITY",
    "STATUS_SLOT",
    "ReaderHost",
    "ReaderProcess",
    "RemoteFake",
    "resolve_factory",
]

log = logging.getLogger(__name__)

# A fresh interpreter imports numpy and the driver's libraries before the device's own timeouts start.
_SPAWN_TIMEOUT_S = 30.0
_REQUEST_TIMEOUT_S = 5.0
_POLL_S = 0.02
# The proxy's board: the status slot holds [fatal error flag, link up].
STATUS_SLOT = SlotSpec("status", (2,), "int64")
# SCHED_FIFO priority of a reader process where permitted: below the Allegro PD loop (50) and the recorder's tick (40),
# above everything at normal priority (a busy host then delays a sample by its own scheduling floor only).
READER_PRIORITY = 30
# SCHED_FIFO priority of the processes that stand in for hardware (the sim world, the fake rig's simulated hand):
# below the readers. A real device's own processor never takes a CPU from the host's readers; here the stand-in
# yields to them, and as the readers are light it loses only their short bursts. At the readers' priority, a reader
# due a frame waited out the stand-in's whole burst (FIFO peers do not preempt): XELA jitter at the tick of up to
# 1.4 ms, the leader's 0.4 ms, against 0.3 and 0.1 ms below it (fake rig with the GIL hog, two runs each).
# Not normal scheduling: at nice -10 the sim world was starved beside two busy loops (follower samples 100 ms old).
SIM_DEVICE_PRIORITY = 25
# The GIL hand-over interval in a reader process (Python's default is 5 ms). A child with several timed threads
# (the sim world's step, its hand stream and its XELA server; a fake server beside its client) then hands a thread
# that is due the GIL within about 1 ms of its deadline instead of up to 5 ms after it.
READER_SWITCH_INTERVAL_S = 0.001


def resolve_factory(path: str) -> Callable[..., Any]:
    """The callable a "package.module:name" string names (imported here: in a child, only the child loads it)."""
    module, _, name = path.partition(":")
    if not module or not name:
        raise ValueError(f"a factory is named 'package.module:name', got {path!r}")
    fn = getattr(importlib.import_module(module), name)
    if not callable(fn):
        raise TypeError(f"{path!r} is not callable")
    return fn  # type: ignore[no-any-return]


# ----------------------------------------------------------------------------------------------------------
# the child
# ----------------------------------------------------------------------------------------------------------


class ReaderHost:
    """The child's side of one device: builds and runs the driver, publishes its samples, answers requests.

    Subclasses implement `start()` (connect; returns facts for the proxy), `stop()`, `error()` and
    `_publish_latest()`, and methods `op_<name>(*args)` for the requests their proxy sends.
    """

    def __init__(self, board: SampleBoard) -> None:
        self.board = board  # the proxy's own board: the whole sample and the status slot
        self.fake: Any = None  # a fake device this child hosts (fake rigs), reached through RemoteFake
        self._targets: list[tuple[SampleBoard, str]] = []
        self._targets_lock = threading.Lock()
        self._status = np.zeros(2, dtype=np.int64)

    # ----- what the subclass provides -----
    def start(self) -> dict[str, Any]:
        raise NotImplementedError

    def stop(self) -> None:
        raise NotImplementedError

    def error(self) -> BaseException | None:
        raise NotImplementedError

    def connected(self) -> bool:
        raise NotImplementedError

    def _publish_latest(self) -> None:
        """Publish the newest sample again (into a board just handed over)."""
        raise NotImplementedError

    # ----- shared -----
    def publish(self, value: npt.ArrayLike, timestamp_ns: int) -> None:
        """Into every board handed over with publish_into (on the reader's thread)."""
        with self._targets_lock:
            targets = list(self._targets)
        for board, slot in targets:
            board.publish(slot, value, timestamp_ns)

    def publish_into(self, board: SampleBoard, slot: str) -> None:
        board.spec(slot)  # raises for a slot the board does not have
        with self._targets_lock:
            self._targets.append((board, slot))
        self._publish_latest()

    def op_stop_publishing(self, slot: str) -> None:
        """Stop publishing into the boards handed over for `slot`, and unmap them."""
        with self._targets_lock:
            keep = [(b, s) for b, s in self._targets if s != slot]
            gone = [b for b, s in self._targets if s == slot]
            self._targets = keep
        for b in gone:
            b.close()

    def update_status(self) -> None:
        """The status slot: fatal error flag, link up (called by the serve loop and after each sample)."""
        status = self._status
        flag = int(self.error() is not None)
        up = int(self.connected())
        if status[0] != flag or status[1] != up:
            status[0], status[1] = flag, up
            self.board.publish(STATUS_SLOT.name, status, time.monotonic_ns())

    def close_boards(self) -> None:
        with self._targets_lock:
            targets, self._targets = self._targets, []
        for b, _ in targets:
            b.close()
        self.board.close()

    def op_fake_get(self, name: str) -> tuple[bool, Any]:
        """(callable?, value) of an attribute of the hosted fake."""
        if self.fake is None:
            raise DriverError("this reader process hosts no fake device")
        value = getattr(self.fake, name)
        return (True, None) if callable(value) else (False, value)

    def op_fake_set(self, name: str, value: Any) -> None:
        if self.fake is None:
            raise DriverError("this reader process hosts no fake device")
        setattr(self.fake, name, value)

    def op_fake_call(self, name: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        if self.fake is None:
            raise DriverError("this reader process hosts no fake device")
        result = getattr(self.fake, name)(*args, **kwargs)
        return None if result is self.fake else result  # a fluent method's `self` stays where it lives


def _reply_error(e: BaseException) -> tuple[Any, ...]:
    """A failed request's reply: the exception itself when it survives pickling, else its class name and text."""
    # Serialisable (what the pipe does) and rebuildable through its reduce protocol (what the parent's
    # unpickling does: deepcopy calls the same constructor), checked without importing pickle here.
    import copy
    from multiprocessing.reduction import ForkingPickler

    try:
        ForkingPickler.dumps(e)
        copy.deepcopy(e)
        return ("failed", e)
    except Exception:
        return ("failed", DriverError(f"{type(e).__name__}: {e}"))


def _realtime(priority: int, name: str) -> bool:
    """SCHED_FIFO `priority` for this thread (and the threads it starts) where permitted; False otherwise."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as e:
        log.info(
            "%s runs without SCHED_FIFO priority %d (%s): grant CAP_SYS_NICE or an rtprio limit", name, priority, e
        )
        return False
    return True


def _child_main(conn: Connection) -> None:
    """Entry point of a reader process: start the host, serve the pipe, stop when told or orphaned."""
    host_path, args, board_desc, parent_pid, log_level, name, priority = conn.recv()
    logging.basicConfig(level=log_level, format=f"%(asctime)s %(levelname)s [{name}] %(message)s")
    _realtime(priority, name)  # before the host starts its threads: they inherit it
    sys.setswitchinterval(READER_SWITCH_INTERVAL_S)
    # Ctrl-C reaches the whole foreground process group: the caller decides when the reader stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    board = SampleBoard.attach(board_desc)
    host: ReaderHost | None = None
    try:
        host = resolve_factory(host_path)(board, *args)
        info = host.start()
        host.update_status()
    except BaseException as e:
        with contextlib.suppress(Exception):
            conn.send(_reply_error(e))
        if host is not None:
            with contextlib.suppress(Exception):
                host.stop()
        board.close()
        return
    try:
        conn.send(("ready", info))
        while not stop.is_set():
            if conn.poll(_POLL_S):
                try:
                    req = conn.recv()
                except (EOFError, OSError):
                    break  # the caller is gone
                if req[0] == "stop":
                    host.stop()
                    conn.send(("ok", None))
                    break
                if req[0] == "board":
                    fd = recv_handle(conn)
                    try:
                        target = SampleBoard.attach({**req[1], "fd": fd})
                        host.publish_into(target, req[2])
                        conn.send(("ok", None))
                    except Exception as e:
                        conn.send(_reply_error(e))
                    finally:
                        os.close(fd)  # the mapping keeps the memory
                    continue
                _send_reply(conn, _serve(host, req))
            host.update_status()
            if os.getppid() != parent_pid:
                log.error("the process that started this reader exited: stopping")
                break
    except (EOFError, OSError):
        pass
    finally:
        with contextlib.suppress(Exception):
            host.stop()
        host.close_boards()


def _send_reply(conn: Connection, reply: tuple[Any, ...]) -> None:
    """Send a request's reply; one that cannot cross the pipe (e.g. a value holding a lambda) is sent as a
    failed request naming why, so the caller gets a typed error and this process keeps serving."""
    from multiprocessing.reduction import ForkingPickler

    try:
        data = ForkingPickler.dumps(reply)
    except Exception as e:
        data = ForkingPickler.dumps(
            ("failed", DriverError(f"the reply cannot be sent to the recorder's process: {type(e).__name__}: {e}"))
        )
    conn.send_bytes(data)  # the caller's recv() unpickles it as it would a send()


def _serve(host: ReaderHost, req: tuple[Any, ...]) -> tuple[Any, ...]:
    op = req[0]
    fn = getattr(host, f"op_{op}", None)
    if fn is None:
        return ("failed", DriverError(f"unknown reader request {op!r}"))
    try:
        return ("ok", fn(*req[1:]))
    except Exception as e:
        return _reply_error(e)


# ----------------------------------------------------------------------------------------------------------
# the caller's side
# ----------------------------------------------------------------------------------------------------------


class ReaderProcess:
    """One reader child: spawn, requests over the pipe, the shared board, death detection; see the module doc.

    name: the process's name in logs ("xela-reader"); host: "module:Class" of its `ReaderHost`; slots: the
    proxy board's slots besides the status slot; where: the device in words, for messages ("XELA stream from
    ws://..."); error_cls: the device's error class for a dead or silent child; realtime_priority: the child's
    SCHED_FIFO priority where permitted (0: normal scheduling).
    """

    def __init__(
        self,
        name: str,
        host: str,
        slots: Sequence[SlotSpec],
        where: str,
        error_cls: type[DriverError],
        realtime_priority: int = READER_PRIORITY,
    ) -> None:
        self.name, self.host, self.where, self.error_cls = name, host, where, error_cls
        self.realtime_priority = int(realtime_priority)
        self.slots = (STATUS_SLOT, *slots)
        self.board: SampleBoard | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._conn: Connection | None = None
        self._lock = threading.Lock()
        self._status = np.zeros(2, dtype=np.int64)
        self._ready = False  # the child said it started

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def running(self) -> bool:
        return self._proc is not None

    def exit_code(self) -> int | None:
        """The child's exit status once it has exited (negative: killed by that signal), else None."""
        return None if self._proc is None else self._proc.poll()

    def spawn(self, args: tuple[Any, ...], extra_fds: Sequence[int] = ()) -> None:
        """Start the child with `args` for its host and return at once (it starts its device meanwhile); `ready()`
        waits for it. Lets a rig start all its readers' interpreters side by side."""
        if self._proc is not None:
            return
        self._ready = False
        self.board = SampleBoard(self.slots)
        mine, theirs = socket.socketpair()
        try:
            # A fresh interpreter (not multiprocessing's spawn, which re-imports the caller's __main__).
            self._proc = subprocess.Popen(
                [sys.executable, "-m", __name__, str(theirs.fileno())],
                pass_fds=(theirs.fileno(), self.board.fd, *extra_fds),
                stdin=subprocess.DEVNULL,
            )
            theirs.close()
            self._conn = Connection(mine.detach())
            level = logging.getLogger().getEffectiveLevel()
            spec = (self.host, args, self.board.describe(), os.getpid(), level, self.name, self.realtime_priority)
            self._conn.send(spec)
        except BaseException:
            with contextlib.suppress(OSError):
                theirs.close()
            self.teardown()
            raise

    def ready(self, timeout_s: float = 10.0) -> Any:
        """Wait for the spawned child's start-up: what its host's start() returned, or raise its error."""
        conn, proc = self._conn, self._proc
        if conn is None or proc is None:
            raise self.error_cls(f"the {self.name} process for the {self.where} was not started")
        try:
            timeout = _SPAWN_TIMEOUT_S + timeout_s
            if not conn.poll(timeout):
                raise self.error_cls(
                    f"the {self.name} process for the {self.where} did not finish start-up within {timeout:.0f} s"
                )
            try:
                reply = conn.recv()
            except (EOFError, OSError):
                raise self.error_cls(
                    f"the {self.name} process for the {self.where} exited during start-up (exit code "
                    f"{proc.poll()}): see its log above"
                ) from None
            if reply[0] != "ready":
                raise reply[1]
            self._ready = True
            return reply[1]
        except BaseException:
            self.teardown()
            raise

    def start(self, args: tuple[Any, ...], extra_fds: Sequence[int] = (), timeout_s: float = 10.0) -> Any:
        """Start the child with `args` for its host; returns what the host's start() returned, or raises its error."""
        self.spawn(args, extra_fds)
        return self.ready(timeout_s)

    def request(self, *req: Any, timeout: float = _REQUEST_TIMEOUT_S) -> Any:
        with self._lock:
            conn, proc = self._conn, self._proc
            if conn is None or proc is None:
                raise self.error_cls(f"the {self.where} is not connected")
            try:
                conn.send(req)
                if not conn.poll(timeout):
                    raise self.error_cls(f"the {self.name} process for the {self.where} did not answer {req[0]!r} "
                                         f"in {timeout:g} s")  # fmt: skip
                reply = conn.recv()
            except (EOFError, OSError):
                raise self.error_cls(self.death_message(proc.poll())) from None
        if reply[0] != "ok":
            raise reply[1]
        return reply[1]

    def publish_into(self, board: SampleBoard, slot: str) -> None:
        """Have the child publish every new sample into `board`'s `slot` (the board's memory goes by fd)."""
        desc = board.describe()
        with self._lock:
            conn, proc = self._conn, self._proc
            if conn is None or proc is None:
                raise self.error_cls(f"the {self.where} is not connected")
            conn.send(("board", {"slots": desc["slots"]}, slot))
            send_handle(conn, board.fd, proc.pid)
            if not conn.poll(_REQUEST_TIMEOUT_S):
                raise self.error_cls(f"the {self.name} process for the {self.where} did not take the sample board")
            reply = conn.recv()
        if reply[0] != "ok":
            raise reply[1]

    def status(self) -> tuple[bool, bool]:
        """(fatal error flagged, link up), from shared memory: no request."""
        board = self.board
        if board is None:
            return False, False
        board.read_into(STATUS_SLOT.name, self._status)
        return bool(self._status[0]), bool(self._status[1])

    def failure(self) -> BaseException | None:
        """The child's death (named, as `error_cls`), or the fatal error its host flagged in shared memory (fetched
        only then); None while it runs without one. A proxy's `error()` keeps the first it sees."""
        code = self.exit_code()
        if code is not None:
            return self.error_cls(self.death_message(code))
        if not self.status()[0]:
            return None
        try:
            error: BaseException | None = self.request("error")
        except self.error_cls as e:
            error = e
        return error

    def death_message(self, code: int | None) -> str:
        how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        return (
            f"the {self.name} process for the {self.where} died ({how}): the device's samples stopped; "
            "reconnect the device (a new session starts a new reader)"
        )

    def stop(self) -> None:
        """Tell the child to stop its driver and exit; wait for it."""
        if self._proc is None:
            return
        if not self._ready:  # still starting (or failed): its SIGTERM handler stops it after start-up
            self._proc.terminate()
        elif self._proc.poll() is None:
            try:
                self.request("stop", timeout=5.0)
            except DriverError as e:
                log.warning("%s process for the %s did not confirm the stop (%s)", self.name, self.where, e)
        self.teardown()

    def teardown(self) -> None:
        proc, self._proc = self._proc, None
        self._ready = False
        if proc is not None:
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                log.error("%s process did not exit within 5 s: terminating it", self.name)
                proc.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=2.0)
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        board, self.board = self.board, None
        if board is not None:
            board.close()


class RemoteFake:
    """The fake device a reader child hosts (fake rigs), as the caller sees it: attributes and methods by request.

    `rig.fakes["xela"].stall(30.0)` runs `stall(30.0)` on the fake in the child; `rig.fakes["xela"].url` reads it;
    `rig.fakes["leader"].drop_rate = 0.3` sets it there.
    """

    def __init__(self, process: ReaderProcess, what: str) -> None:
        object.__setattr__(self, "_process", process)
        object.__setattr__(self, "_what", what)

    def __setattr__(self, name: str, value: Any) -> None:
        """`remote.drop_rate = 0.3` sets the fake's attribute where it runs."""
        self._process.request("fake_set", name, value)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        is_callable, value = self._process.request("fake_get", name)
        if not is_callable:
            return value

        def call(*args: Any, **kwargs: Any) -> Any:
            return self._process.request("fake_call", name, args, kwargs)

        return call

    def __repr__(self) -> str:
        return f"RemoteFake({self._what} in pid {self._process.pid})"


if __name__ == "__main__":  # a reader process: `python -m tasa_data.drivers.reader_process FD`
    _child_main(Connection(int(sys.argv[1])))
