"""Live Rerun display for recording (`tasa-record --display`): logs on its own thread, never blocks the caller.

The recorder's 10 Hz tick hands each frame to `LiveDisplay.log_frame`, which only copies the arrays and
puts them on a bounded queue; the `viz-live` thread does the Rerun work. When the queue is full (the
viewer or the disk is slow) the frame is dropped and counted: the display may skip, the recording never
waits. `close()` drains what is queued, flushes the sink and stops the thread.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tasa_data.hand import HandProfile
from tasa_data.viz.geometry import FingerChains, TaxelFrames

log = logging.getLogger(__name__)

_STOP = object()


class LiveDisplay:
    """Streams recorder frames to Rerun (a spawned viewer, an .rrd file, or a running viewer).

    profile: the hand profile of the frames. spawn: start a local viewer. save_path: write an .rrd
    (headless). Neither: connect to a viewer already running at the default gRPC address.
    queue_size: frames buffered before new ones are dropped. taxel_frames / finger_chains: FK seam.
    """

    def __init__(
        self,
        profile: HandProfile,
        spawn: bool = False,
        save_path: str | Path | None = None,
        *,
        queue_size: int = 32,
        taxel_frames: TaxelFrames | None = None,
        finger_chains: FingerChains | None = None,
        application_id: str = "tasa_record",
        heat_max: float | None = None,
    ) -> None:
        import rerun as rr

        from tasa_data.viz.blueprint import episode_blueprint
        from tasa_data.viz.logger import EpisodeLogger

        self.profile = profile
        self.rec = rr.RecordingStream(application_id)
        blueprint = episode_blueprint(profile, live=True)
        if save_path is not None:
            Path(save_path).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(save_path), default_blueprint=blueprint)
        elif spawn:
            self.rec.spawn(default_blueprint=blueprint)
        else:
            self.rec.connect_grpc(default_blueprint=blueprint)
        self.logger = EpisodeLogger(
            self.rec, profile, taxel_frames=taxel_frames, finger_chains=finger_chains, heat_max=heat_max
        )
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, int(queue_size)))
        self._lock = threading.Lock()
        self.dropped = 0
        self.logged = 0
        self.errors = 0
        self._index = 0
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="viz-live", daemon=True)
        self._thread.start()

    def log_frame(self, frame: Mapping[str, Any], health: Mapping[str, Any] | None = None) -> bool:
        """Queue one frame for display; returns False (and counts a drop) when the queue is full or closed."""
        if self._closed:
            with self._lock:
                self.dropped += 1
            return False
        # Copy: the recorder may reuse its buffers after this returns.
        item = (
            self._index,
            {k: (np.array(v, copy=True) if isinstance(v, np.ndarray) else v) for k, v in frame.items()},
            _copy_health(health),
        )
        self._index += 1
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            with self._lock:
                self.dropped += 1
            return False
        return True

    def stats(self) -> dict[str, int]:
        """Frames logged, dropped (queue full) and failed (bad frame) so far."""
        with self._lock:
            return {"logged": self.logged, "dropped": self.dropped, "errors": self.errors}

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                break
            index, frame, health = item
            try:
                self.logger.log_frame(index, frame, health)
                with self._lock:
                    self.logged += 1
            except Exception as e:  # a bad frame must not end the display; count it and say why once
                with self._lock:
                    self.errors += 1
                    first = self.errors == 1
                if first:
                    log.warning("live display could not log frame %d: %s", index, e)

    def close(self, timeout_s: float = 10.0) -> None:
        """Drain the queue, stop the `viz-live` thread and flush the Rerun sink (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)  # blocking put: close() is not called from the real-time loop
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("live display thread did not stop within %.0f s", timeout_s)
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()
        s = self.stats()
        log.info("live display closed: %d frames shown, %d dropped, %d failed", s["logged"], s["dropped"], s["errors"])

    def __enter__(self) -> LiveDisplay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _copy_health(health: Mapping[str, Any] | None) -> dict:
    if not health:
        return {}
    return {k: (_copy_health(v) if isinstance(v, Mapping) else v) for k, v in health.items()}
