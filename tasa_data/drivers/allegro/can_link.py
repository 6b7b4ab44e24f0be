"""A point-to-point CAN link between two processes: what the CAN cable is to the simulated hand.

python-can's `virtual` interface only connects buses inside one process, so a driver whose PD loop runs in
its own process (`AllegroConfig.pd_isolation`) cannot reach a `SimulatedAllegro` over it. This bus carries
classic CAN frames over a Unix SOCK_SEQPACKET socket instead: the hand's end listens on a socket path
(`channel`, no `peer`), the driver's end connects to it (`channel` = its own name, `peer` = the hand's path).
One packet is one frame, or a burst of frames sent at once (`send_burst`: the simulated hand's four position
frames, the PD loop's four torque frames), so frames are never split, and the receiver wakes once per burst as a
driver wakes once per USB transfer of a CAN adapter; the kernel queues a few hundred packets while a process is
not running, as the adapter's receive queue does. A driver that restarts simply
connects again: the newer connection replaces the old one. Sends never block: a frame that finds the queue
full (at once by default; `send_wait_s` > 0 waits that long first), or no peer at all, is dropped and
counted (`frames_dropped`), as on a bus with an overflowing or absent receiver.

It is registered with python-can as the `tasa_link` interface (an entry point in pyproject.toml), so
`can.Bus(interface="tasa_link", channel=..., peer=...)` builds it by name in any process.
`link_pair(directory)` gives the two ends' paths. Only for the simulated hand and tests.
"""

from __future__ import annotations

import collections
import contextlib
import os
import select
import socket
import struct
import time
from collections.abc import Sequence
from pathlib import Path

import can

__all__ = ["INTERFACE", "CanLinkBus", "link_pair"]

INTERFACE = "tasa_link"

# arbitration id, flags (remote, error, extended), dlc, data, the sender's time.time()
_FRAME = struct.Struct("<IBB8sd")
_MAX_BURST = 16  # frames in one packet at most (a burst of the four fingers' frames, with room)
_REMOTE, _ERROR, _EXTENDED = 1, 2, 4
_CONNECT_TIMEOUT_S = 5.0


def _pack(msg: can.Message) -> bytes:
    flags = (
        (_REMOTE if msg.is_remote_frame else 0)
        | (_ERROR if msg.is_error_frame else 0)
        | (_EXTENDED if msg.is_extended_id else 0)
    )
    return _FRAME.pack(msg.arbitration_id, flags, msg.dlc, bytes(msg.data), msg.timestamp or time.time())


def link_pair(directory: str | os.PathLike[str]) -> tuple[str, str]:
    """Paths (driver end, hand end) for one link inside `directory` (keep it short: socket paths are limited)."""
    d = Path(directory)
    return str(d / "driver.sock"), str(d / "hand.sock")


class CanLinkBus(can.BusABC):
    """One end of a CAN link: without `peer` it listens on `channel` (the hand), with `peer` it connects to it."""

    def __init__(
        self,
        channel: str,
        peer: str | None = None,
        send_wait_s: float = 0.0,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: object,
    ) -> None:
        self._own = str(channel)
        self._peer = None if peer in (None, "") else str(peer)
        self.send_wait_s = float(send_wait_s)
        self.frames_dropped = 0
        self._listener: socket.socket | None = None
        self._conn: socket.socket | None = None
        self._pending: collections.deque[can.Message] = collections.deque()  # frames of a burst not yet returned
        super().__init__(channel=self._own, can_filters=can_filters, **kwargs)
        self.channel_info = f"tasa_link {self._own}" + ("" if self._peer is None else f" -> {self._peer}")
        try:
            if self._peer is None:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self._own)  # a socket file left by a killed process
                self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
                self._listener.bind(self._own)
                self._listener.listen(1)
                self._listener.setblocking(False)
            else:
                self._conn = self._connect(self._peer)
        except OSError as e:
            self._close_sockets()
            self._is_shutdown = True
            raise can.CanInitializationError(f"cannot open the CAN link {self.channel_info}: {e}") from None

    @staticmethod
    def _connect(path: str) -> socket.socket:
        deadline = time.monotonic() + _CONNECT_TIMEOUT_S
        while True:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                sock.connect(path)
                sock.setblocking(False)
                return sock
            except (FileNotFoundError, ConnectionRefusedError):
                sock.close()
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.01)

    def _accept(self, timeout: float | None) -> bool:
        """Listening end: take a (new) connection from the driver's end; True when one is there."""
        assert self._listener is not None
        if timeout is None or timeout > 0:
            ready, _, _ = select.select([self._listener], [], [], timeout)
            if not ready:
                return False
        try:
            conn, _ = self._listener.accept()
        except BlockingIOError:
            return False
        conn.setblocking(False)
        if self._conn is not None:
            self._conn.close()
        self._conn = conn
        return True

    def _peer_gone(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._listener is None:
            raise can.CanOperationError(f"CAN link {self.channel_info}: the other end closed the link")

    def _send_to_closed(self, n_frames: int = 1) -> None:
        self.frames_dropped += n_frames
        if self._listener is None:
            self._peer_gone()
        # The listening end keeps the connection: the frames the driver sent before it closed (its shut-down
        # sequence) are still queued, and recv reads them before it meets the end of the link.

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._send_packet(_pack(msg), 1, timeout)

    def send_burst(self, msgs: Sequence[can.Message], timeout: float | None = None) -> None:
        """Send frames back to back in one packet: the receiver reads them one by one, in order, with one wake-up.
        A full queue (or no peer) drops the whole burst, counted per frame."""
        if not 0 < len(msgs) <= _MAX_BURST:
            raise ValueError(f"a burst is 1 to {_MAX_BURST} frames, got {len(msgs)}")
        self._send_packet(b"".join(_pack(m) for m in msgs), len(msgs), timeout)

    def _send_packet(self, packet: bytes, n_frames: int, timeout: float | None) -> None:
        if self._conn is None and self._listener is not None:
            self._accept(0.0)
        conn = self._conn
        if conn is None:
            self.frames_dropped += n_frames  # nobody on the bus
            return
        wait = self.send_wait_s if timeout is None else min(timeout, self.send_wait_s)
        try:
            conn.send(packet)
        except BlockingIOError:  # the receiver's queue is full: wait a little, then drop
            _, writable, _ = select.select([], [conn], [], wait)
            try:
                if writable:
                    conn.send(packet)
                else:
                    self.frames_dropped += n_frames
            except BlockingIOError:
                self.frames_dropped += n_frames
            except (BrokenPipeError, ConnectionResetError):
                self._send_to_closed(n_frames)
        except (BrokenPipeError, ConnectionResetError):
            self._send_to_closed(n_frames)
        except OSError as e:
            raise can.CanOperationError(f"CAN link {self.channel_info} send failed: {e}") from None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._pending:  # the rest of a burst
            return self._pending.popleft(), False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            conn = self._conn
            if conn is None:
                if self._listener is None or not self._accept(left):
                    return None, False
                continue
            try:
                raw = conn.recv(_FRAME.size * _MAX_BURST)
            except BlockingIOError:
                # Wait for a frame, or (listening end) for a driver that connects anew: it replaces the old link.
                watch = [conn] if self._listener is None else [conn, self._listener]
                ready, _, _ = select.select(watch, [], [], left)
                if self._listener is not None and self._listener in ready:
                    self._accept(0.0)
                    continue
                if not ready:
                    return None, False
                continue
            except ConnectionResetError:
                # The other end closed with frames of ours unread: the kernel reports that once, but the frames
                # it sent before closing are still queued here, so read on until the end of the link.
                continue
            except OSError as e:
                raise can.CanOperationError(f"CAN link {self.channel_info} receive failed: {e}") from None
            if not raw:  # the other end closed
                self._peer_gone()
                continue
            if len(raw) % _FRAME.size:
                raise can.CanOperationError(
                    f"CAN link {self.channel_info} got a {len(raw)}-byte packet, not a whole number of frames"
                )
            msgs = [self._unpack(raw[i : i + _FRAME.size]) for i in range(0, len(raw), _FRAME.size)]
            self._pending.extend(msgs[1:])
            return msgs[0], False

    def _unpack(self, raw: bytes) -> can.Message:
        aid, flags, dlc, data, ts = _FRAME.unpack(raw)
        remote = bool(flags & _REMOTE)
        return can.Message(
            timestamp=ts,
            arbitration_id=aid,
            is_extended_id=bool(flags & _EXTENDED),
            is_remote_frame=remote,
            is_error_frame=bool(flags & _ERROR),
            dlc=dlc,
            data=None if remote else data[: min(dlc, 8)],
            channel=self._own,
        )

    def _close_sockets(self) -> None:
        for sock in (self._conn, self._listener):
            if sock is not None:
                sock.close()
        self._conn = None
        if self._listener is not None:
            self._listener = None
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self._own)

    def shutdown(self) -> None:
        super().shutdown()
        self._close_sockets()
