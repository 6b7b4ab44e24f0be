"""The Allegro PD process's shared-memory block: its layout, the mapping, and a read-only view of the state.

Kept apart from `process.py` (which imports python-can and the driver) so the tick process can read
the hand's latest state with nothing but numpy loaded. Targets go from the caller to the PD process and
each cycle's state comes back, each behind a sequence number that is odd while it is written.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import re
import tempfile
import time
from typing import Any

import numpy as np
import numpy.typing as npt

# int64 slots of the shared block
_TGT_SEQ, _TGT_T, _ST_SEQ, _ST_T, _ST_CYCLE, _STATUS, _N_INTS = 0, 1, 2, 3, 4, 5, 8
# float64 vectors after the ints, each n joints long: target set by the caller, then the state
_TGT, _Q, _QD, _PWM, _TIF, _N_VECS = 0, 1, 2, 3, 4, 5
_INT_BYTES = _N_INTS * 8


SHM_PREFIX = "tasa-allegro"
_SHM_NAME_RE = re.compile(rf"^{SHM_PREFIX}-(\d+)-\d+$")


def shm_dir() -> str:
    """Where the shared block's file is made: /dev/shm when the system has it, else the temp folder."""
    return "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_blocks(directory: str | None = None) -> list[str]:
    """Unlink the shared-block files (`tasa-allegro-PID-*`) whose creating process is dead; the paths removed.

    A block is unlinked as soon as it is made, so only a version before that, or a kill in the microseconds
    between the two calls, leaves one; `AllegroHandProcess.connect` runs this before it makes its own.
    """
    base = directory or shm_dir()
    removed = []
    with contextlib.suppress(OSError):
        for name in os.listdir(base):
            m = _SHM_NAME_RE.match(name)
            if m is None or _pid_alive(int(m.group(1))):
                continue
            with contextlib.suppress(OSError):
                os.unlink(os.path.join(base, name))
                removed.append(os.path.join(base, name))
    return removed


class _Block:
    """The shared memory: a small file in /dev/shm, unlinked as soon as it is made (so a process killed with
    SIGKILL leaves nothing behind), mapped by both processes from its fd; int64 slots, float64 vectors."""

    def __init__(self, path: str, n: int, create: bool = False, fd: int | None = None) -> None:
        self.path, self.n = path, n
        size = _INT_BYTES + _N_VECS * n * 8
        self.fd: int | None = None  # kept open by the creator: the PD process maps the block from it
        if fd is not None:
            self._mm = mmap.mmap(fd, size)
        else:
            fd = os.open(path, os.O_RDWR | (os.O_CREAT | os.O_EXCL if create else 0), 0o600)
            try:
                if create:
                    os.unlink(path)  # from here only the fd names it, as the recorder's SampleBoard does
                    os.ftruncate(fd, size)
                self._mm = mmap.mmap(fd, size)
            except BaseException:
                os.close(fd)
                raise
            if create:
                self.fd = fd
            else:
                os.close(fd)
        self.ints: npt.NDArray[np.int64] = np.ndarray((_N_INTS,), dtype=np.int64, buffer=self._mm)
        vecs: npt.NDArray[np.float64] = np.ndarray((_N_VECS * n,), dtype=np.float64, buffer=self._mm, offset=_INT_BYTES)
        self.vec = [vecs[i * n : (i + 1) * n] for i in range(_N_VECS)]

    @staticmethod
    def new_path() -> str:
        return os.path.join(shm_dir(), f"{SHM_PREFIX}-{os.getpid()}-{time.monotonic_ns()}")

    def close(self, unlink: bool = False) -> None:
        # The numpy views must go before the mapping can be closed.
        self.ints = np.zeros(0, dtype=np.int64)
        self.vec = []
        with contextlib.suppress(BufferError, ValueError):
            self._mm.close()
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.close(self.fd)
            self.fd = None
        if unlink:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)


class SharedStateView:
    """The latest PD-cycle state of a running `AllegroHandProcess`, read from any process (the tick process).

    `describe` is what `AllegroHandProcess.shared_state()` returns. `read_into(q, target, index)` copies the
    measured joint angles and the target in force at `index` (bus order) and returns the cycle's timestamp_ns,
    0 before the first cycle.
    """

    def __init__(self, describe: dict[str, int]) -> None:
        self._block = _Block("", int(describe["n"]), fd=int(describe["fd"]))

    def read_into(
        self, q: npt.NDArray[np.float64], target: npt.NDArray[np.float64], index: npt.NDArray[np.integer[Any]]
    ) -> int:
        b = self._block
        ints, vec = b.ints, b.vec
        while True:
            seq = int(ints[_ST_SEQ])
            if seq == 0:
                return 0
            if seq & 1:
                time.sleep(0)
                continue
            q[...] = vec[_Q][index]
            target[...] = vec[_TIF][index]
            t_ns = int(ints[_ST_T])
            if int(ints[_ST_SEQ]) == seq:
                return t_ns

    def close(self) -> None:
        self._block.close()
