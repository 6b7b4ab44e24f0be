"""One episode's frames as they are recorded: preallocated arrays filled by the tick thread, one row per tick.

The tick thread only copies each stream's values into the next row (no allocation, no disk); a camera's
frames are kept by reference (the camera makes a new array per frame), so the tick never copies an image.
When the episode ends the rows become the `frames` dict of the dataset contract for
`DatasetWriter.write_episode`, which stacks and encodes the camera frames on its own thread.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from tasa_data.datasets.sidecar import CameraSpec
from tasa_data.hand import TIMING_STREAMS, HandProfile, timing_key
from tasa_data.recorders.sync import Tick

# Which synchronizer stream fills which dataset feature.
FEATURE_STREAMS = {"observation.state": "follower", "observation.tactile": "tactile", "action": "action"}


class EpisodeBuffer:
    """Rows of the dataset contract for one episode, plus optional ground truth (simulated rig) per tick.

    cameras: the rig's cameras; each adds its frames (one reference per tick) and its frame-time column.
    """

    def __init__(self, profile: HandProfile, capacity: int, cameras: Sequence[CameraSpec] = ()) -> None:
        self.profile = profile
        self.capacity = max(int(capacity), 1)
        spec = profile.feature_spec()
        self.cameras = tuple(cameras)
        for cam in self.cameras:
            spec[cam.timing_key] = cam.features()[cam.timing_key]
        self._arrays: dict[str, np.ndarray] = {
            key: np.zeros((self.capacity, *ft["shape"]), dtype=ft["dtype"]) for key, ft in spec.items()
        }
        self._images: dict[str, list[Any]] = {cam.feature_key: [None] * self.capacity for cam in self.cameras}
        self._gt: dict[str, np.ndarray] = {}
        self.length = 0

    def _grow(self) -> None:
        self.capacity *= 2
        self._arrays = {k: np.resize(a, (self.capacity, *a.shape[1:])) for k, a in self._arrays.items()}
        self._gt = {k: np.resize(a, (self.capacity, *a.shape[1:])) for k, a in self._gt.items()}
        for frames in self._images.values():
            frames.extend([None] * (self.capacity - len(frames)))

    def append(self, tick: Tick, ground_truth: dict[str, Any] | None = None) -> None:
        """Copy one tick into the next row (called on the tick thread)."""
        i = self.length
        if i >= self.capacity:
            self._grow()
        arrays = self._arrays
        for key, stream in FEATURE_STREAMS.items():
            arrays[key][i] = tick.values[stream]
        arrays[timing_key("tick")][i, 0] = tick.tick_ns
        for stream in TIMING_STREAMS[1:]:
            arrays[timing_key(stream)][i, 0] = tick.stamps.get(stream, 0)
        for cam in self.cameras:
            self._images[cam.feature_key][i] = tick.values[cam.stream]  # a reference, not a copy
            arrays[cam.timing_key][i, 0] = tick.stamps.get(cam.stream, 0)
        if ground_truth:
            for k, v in ground_truth.items():
                a = np.asarray(v)
                if a.dtype == object:
                    continue
                if k not in self._gt:
                    self._gt[k] = np.zeros((self.capacity, *a.shape), dtype=a.dtype)
                if self._gt[k].shape[1:] == a.shape:
                    self._gt[k][i] = a
        self.length = i + 1

    def frames(self, task_string: str) -> dict[str, Any]:
        """The episode as the writer takes it (copies trimmed to the recorded length; camera frames as a list
        of the kept arrays, stacked by the writer off the real-time threads)."""
        out: dict[str, Any] = {k: a[: self.length].copy() for k, a in self._arrays.items()}
        for key, images in self._images.items():
            out[key] = images[: self.length]
        out["task"] = task_string
        return out

    def ground_truth(self) -> dict[str, np.ndarray]:
        return {k: a[: self.length].copy() for k, a in self._gt.items()}

    def last_frame(self) -> dict[str, np.ndarray]:
        """The latest row (for the live display; camera frames are not included)."""
        i = max(self.length - 1, 0)
        return {k: a[i] for k, a in self._arrays.items()}
