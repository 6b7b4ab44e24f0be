"""Process pools for batch work (generation, closed-loop trials) whose workers end when their parent does.

A spawned worker of a plain `ProcessPoolExecutor` holds both ends of its call queue, so when the parent is
killed (Ctrl-C twice, `kill -9`, an out-of-memory kill) nothing tells it: it finishes its batch, then waits for
work forever and keeps its memory. Workers made here watch their parent and exit as soon as it is gone.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from typing import Any

# How often a worker checks that its parent still lives (it then exits within about this long).
PARENT_POLL_S = 0.5
# The exit status of a worker that found itself orphaned (no one reads it: its parent is gone).
ORPHAN_EXIT = 3


def _watch_parent(parent: int) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(ORPHAN_EXIT)  # no cleanup to do: the parent that wanted the results is gone
        time.sleep(PARENT_POLL_S)


def _init(parent: int, initializer: Callable[..., Any] | None, initargs: tuple[Any, ...]) -> None:
    if os.getppid() != parent:  # the parent died while this worker was starting
        os._exit(ORPHAN_EXIT)
    threading.Thread(target=_watch_parent, args=(parent,), name="parent-watch", daemon=True).start()
    if initializer is not None:
        initializer(*initargs)


def spawn_pool(
    workers: int, initializer: Callable[..., Any] | None = None, initargs: tuple[Any, ...] = ()
) -> concurrent.futures.ProcessPoolExecutor:
    """A pool of `workers` spawned processes that exit when this process dies; `initializer(*initargs)` runs
    in each worker first, as with ProcessPoolExecutor (it and its arguments must be picklable)."""
    return concurrent.futures.ProcessPoolExecutor(
        workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init,
        initargs=(os.getpid(), initializer, initargs),
    )
