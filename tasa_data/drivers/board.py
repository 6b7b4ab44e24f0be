"""The sample board: each stream's latest sample in shared memory, readable from another process without locks.

Device readers (a driver's thread, or a reader process of its own: `drivers/reader_process.py`) publish every
new sample into the stream's slot; the recorder's tick process (`recorders/tick_process.py`) reads the slots
at each deadline. It lives with the drivers (numpy only) so a reader process can publish without importing
anything of the recorder; `tasa_data.recorders.board` re-exports it.

A slot has two buffers, each a seqlock (its sequence number is odd while it is written), and a count of
completed writes that says which buffer is newest. The writer always fills the other buffer, so a reader never
waits for a write in progress (a camera frame's copy can let the writer's GIL go mid-write): it reads the
newest complete one, and retries only if two whole writes overtook it.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

_Array = npt.NDArray[Any]

_SEQ = 8  # per slot: int64 count of completed writes, then two buffers of
_BUF_HEAD = 16  # int64 seqlock, int64 timestamp_ns, and the value


def shm_dir() -> str:
    """Where shared-memory files go: /dev/shm when the system has it, else the temp folder."""
    return "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()


def shm_file(size: int, prefix: str) -> tuple[int, mmap.mmap]:
    """A shared-memory file of `size` bytes, already unlinked: (its fd, a mapping). Another process maps it from
    the fd (passed with `pass_fds`), so a process killed with SIGKILL leaves nothing behind in /dev/shm."""
    path = os.path.join(shm_dir(), f"{prefix}-{os.getpid()}-{time.monotonic_ns()}")
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.unlink(path)
        os.ftruncate(fd, size)
        return fd, mmap.mmap(fd, size)
    except BaseException:
        os.close(fd)
        raise


def _aligned(n: int) -> int:
    return (n + 63) // 64 * 64  # slots on their own cache lines


@dataclass(frozen=True)
class SlotSpec:
    """One stream's slot: its name and the shape and dtype of its values."""

    name: str
    shape: tuple[int, ...]
    dtype: str = "float32"

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * np.dtype(self.dtype).itemsize


class SampleBoard:
    """Shared memory with one latest-sample slot per stream; `publish()` from the producer's thread, `read()` anywhere.

    Create it with slot specs (it owns the memory); `SampleBoard.attach(board.describe())` maps the same memory
    in a process started with the board's `fd` in its `pass_fds` (or in this one). `published` counts the writes
    of every process (it is read from the shared memory); `rejected` only this process's.
    """

    def __init__(self, slots: Sequence[SlotSpec], fd: int | None = None) -> None:
        names = [s.name for s in slots]
        if len(set(names)) != len(names):
            raise ValueError(f"slot names must be distinct, got {names}")
        self.slots = tuple(slots)
        self._owner = fd is None
        offsets, off = {}, 0
        for s in self.slots:
            offsets[s.name] = off
            off += _SEQ + 2 * _aligned(_BUF_HEAD + s.nbytes)
            off = _aligned(off)
        size = max(off, 64)
        if fd is None:
            self.fd, self._mm = shm_file(size, "tasa-board")
        else:
            self.fd, self._mm = fd, mmap.mmap(fd, size)
        self._count: dict[str, _Array] = {}
        self._heads: dict[str, tuple[_Array, _Array]] = {}
        self._values: dict[str, tuple[_Array, _Array]] = {}
        for s in self.slots:
            o = offsets[s.name]
            self._count[s.name] = np.ndarray((1,), dtype=np.int64, buffer=self._mm, offset=o)
            b0, b1 = (o + _SEQ + b * _aligned(_BUF_HEAD + s.nbytes) for b in (0, 1))
            self._heads[s.name] = (
                np.ndarray((2,), dtype=np.int64, buffer=self._mm, offset=b0),
                np.ndarray((2,), dtype=np.int64, buffer=self._mm, offset=b1),
            )
            self._values[s.name] = (
                np.ndarray(s.shape, dtype=s.dtype, buffer=self._mm, offset=b0 + _BUF_HEAD),
                np.ndarray(s.shape, dtype=s.dtype, buffer=self._mm, offset=b1 + _BUF_HEAD),
            )
        self._locks = {s.name: threading.Lock() for s in self.slots}
        self._published_at_close: dict[str, int] | None = None
        self.rejected = dict.fromkeys(names, 0)

    @classmethod
    def attach(cls, description: dict[str, Any]) -> SampleBoard:
        """Map a board another process created, from its `describe()`."""
        slots = [SlotSpec(n, tuple(shape), dtype) for n, shape, dtype in description["slots"]]
        return cls(slots, fd=int(description["fd"]))

    def describe(self) -> dict[str, Any]:
        """JSON-safe: what `attach()` needs."""
        return {"fd": self.fd, "slots": [[s.name, list(s.shape), s.dtype] for s in self.slots]}

    def spec(self, name: str) -> SlotSpec:
        for s in self.slots:
            if s.name == name:
                return s
        raise KeyError(f"no slot {name!r} on this board (slots: {[s.name for s in self.slots]})")

    def publish(self, name: str, value: npt.ArrayLike, timestamp_ns: int) -> bool:
        """Store a stream's newest sample; a value of the wrong shape is counted in `rejected`, not stored.

        After close() (a driver thread's last sample racing the rig's disconnect) it stores nothing.
        """
        buffers = self._values.get(name)
        if buffers is None:
            if all(s.name != name for s in self.slots):
                raise KeyError(f"no slot {name!r} on this board (slots: {[s.name for s in self.slots]})")
            return False
        value = np.asarray(value)
        if value.shape != buffers[0].shape:
            self.rejected[name] += 1
            return False
        count = self._count[name]
        with self._locks[name]:  # one writer at a time per slot, whichever thread publishes
            n = int(count[0]) + 1
            head, dst = self._heads[name][n & 1], self._values[name][n & 1]
            head[0] += 1  # odd: this buffer is being written
            dst[...] = value
            head[1] = timestamp_ns
            head[0] += 1
            count[0] = n  # the newest complete buffer is now this one
        return True

    @property
    def published(self) -> dict[str, int]:
        """Per slot, the writes completed so far by every process that publishes into this board (a copy)."""
        if self._published_at_close is not None:
            return dict(self._published_at_close)
        return {name: int(count[0]) for name, count in self._count.items()}

    def read_into(self, name: str, out: _Array) -> int:
        """Copy the slot's newest complete value into `out`; returns its timestamp_ns, 0 before the first publish."""
        count, heads, values = self._count[name], self._heads[name], self._values[name]
        while True:
            n = int(count[0])
            if n == 0:
                return 0
            b = n & 1
            seq = int(heads[b][0])
            if seq & 1:  # the writer has started the next-but-one write here: the other buffer is complete
                b ^= 1
                seq = int(heads[b][0])
                if seq & 1:
                    continue
            out[...] = values[b]
            ts = int(heads[b][1])
            if int(heads[b][0]) == seq:
                return ts
            # overwritten while copied (two whole writes overtook this read): take the newest again

    def read(self, name: str) -> tuple[_Array, int] | None:
        """A copy of the slot's latest (value, timestamp_ns), or None before the first publish."""
        out = np.empty_like(self._values[name][0])
        ts = self.read_into(name, out)
        return None if ts == 0 else (out, ts)

    def close(self) -> None:
        """Unmap; the creator also closes the memory's fd."""
        if self._published_at_close is None:
            self._published_at_close = self.published
        self._count, self._heads, self._values = {}, {}, {}
        with contextlib.suppress(BufferError, ValueError):
            self._mm.close()
        if self._owner:
            with contextlib.suppress(OSError):
                os.close(self.fd)
