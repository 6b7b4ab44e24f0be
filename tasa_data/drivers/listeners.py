"""Callbacks a driver runs on its own thread with each new sample (e.g. to copy it into shared memory).

One `Listeners` per driver: add/remove replace a tuple (copy-on-write), so the driver's thread iterates it
without a lock, and with none registered the cost is one attribute check (`if listeners.fns:`). A callback
that raises is counted and its first message kept and logged once; it never stops the driver's thread.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)


class Listeners:
    """The callbacks of one driver. what(): names the driver in the one warning; kind: "sample" or "frame"."""

    def __init__(self, what: Callable[[], str], kind: str = "sample") -> None:
        self.fns: tuple[Callable[[Any], None], ...] = ()
        self._what = what
        self._kind = kind
        self._lock = threading.Lock()  # serialises add/remove and the error count
        self.errors = 0
        self.error: str | None = None

    def add(self, fn: Callable[[Any], None]) -> None:
        with self._lock:
            self.fns = (*self.fns, fn)

    def remove(self, fn: Callable[[Any], None]) -> None:
        """Drop fn's earliest registration; a no-op if it is not registered."""
        with self._lock:
            fns = list(self.fns)
            if fn in fns:
                fns.remove(fn)
                self.fns = tuple(fns)

    def notify(self, item: Any) -> None:
        """Call every listener with item, in the order added."""
        for fn in self.fns:
            try:
                fn(item)
            except Exception as e:  # a listener must never stop the driver's thread
                with self._lock:
                    self.errors += 1
                    first = self.error is None
                    if first:
                        self.error = f"{self._kind} listener {fn!r} raised {type(e).__name__}: {e}"
                if first:
                    log.warning("%s: %s (logged once; counted in health()['listener_errors'])",
                                self._what(), self.error, exc_info=True)  # fmt: skip

    def health(self) -> dict[str, Any]:
        return {"listener_errors": self.errors, "listener_error": self.error}
