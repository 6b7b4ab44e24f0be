"""Teleoperation: the leader's calibrated joint angles become the follower hand's targets, at the leader's rate.

The `teleop` thread runs from connect to disconnect, independent of recording: it forwards each new leader
sample (`follower_targets()`) to the hand (`set_targets`) as soon as it arrives. When the leader's sample is
older than `stale_after_s`, or the loop is told to hold (a fault, a pause), it sends nothing: the hand's PD
loop keeps the target in force, so the hand holds where it is.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Protocol

import numpy as np

log = logging.getLogger(__name__)


class LeaderLike(Protocol):
    def follower_targets(self) -> tuple[np.ndarray, int] | None: ...


class HandLike(Protocol):
    def set_targets(self, q: np.ndarray) -> None: ...


class TeleopLoop:
    """Leader -> follower forwarding on the `teleop` thread; `hold()` / `release()` pause it safely.

    poll_s: how often the thread looks for a new leader sample (well under the leader's period).
    stale_after_s: a leader sample older than this is not forwarded (the hand holds).
    """

    def __init__(
        self,
        leader: LeaderLike,
        hand: HandLike,
        poll_s: float = 0.001,
        stale_after_s: float = 0.1,
        clock=time.monotonic_ns,
    ) -> None:
        self.leader = leader
        self.hand = hand
        self.poll_s = float(poll_s)
        self.stale_after_ns = int(stale_after_s * 1e9)
        self.clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._hold_reason: str | None = None
        self.forwarded = 0
        self.stale_polls = 0
        self.errors = 0
        self.last_error: str | None = None
        self._last_ts: int | None = None
        self._times: list[int] = []

    def start(self) -> TeleopLoop:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="teleop", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def __enter__(self) -> TeleopLoop:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def hold(self, reason: str) -> None:
        """Stop forwarding: the hand keeps its current target until release()."""
        self._hold_reason = reason

    def release(self) -> None:
        self._hold_reason = None

    @property
    def holding(self) -> str | None:
        """Why the hand is held (None while teleoperating)."""
        return self._hold_reason

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            r = self.leader.follower_targets()
            if r is None:
                continue
            q, ts = r
            if ts == self._last_ts:
                continue
            if self.clock() - ts > self.stale_after_ns:
                self.stale_polls += 1
                continue
            self._last_ts = ts
            if self._hold_reason is not None:
                continue
            try:
                self.hand.set_targets(q)
            except Exception as e:  # a bad target is counted and skipped; the hand holds the last good one
                self.errors += 1
                self.last_error = str(e)
                continue
            self.forwarded += 1
            self._times.append(ts)
            if len(self._times) > 256:
                del self._times[:128]

    def health(self) -> dict[str, Any]:
        times = self._times[-64:]
        rate = 0.0
        if len(times) >= 2 and times[-1] > times[0]:
            rate = (len(times) - 1) / ((times[-1] - times[0]) / 1e9)
        return {
            "forwarded": self.forwarded,
            "rate_hz": rate,
            "stale_polls": self.stale_polls,
            "errors": self.errors,
            "last_error": self.last_error,
            "holding": self._hold_reason,
        }
