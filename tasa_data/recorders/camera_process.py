"""The rig's camera read in a process of its own (`camera-reader`), out of reach of the recorder's GIL.

`CameraProcess(config, factory)` has the interface the recorder uses of a camera (connect, disconnect,
`latest() -> CameraFrame`, error, health, config); the camera itself (`FakeCamera` or `OpenCVCameraAdapter`,
named by `factory`) runs in `python -m tasa_data.drivers.reader_process`, and each frame goes into shared
memory on its capture thread: into the proxy's board, and into any `SampleBoard` slot handed over with
`publish_into(board, slot)` (the recorder's image slot, read by the tick process). A fake camera is reached
for fault injection through `remote_fake()`. See `drivers/reader_process.py` for the process's life cycle.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from tasa_data.drivers.board import SampleBoard, SlotSpec
from tasa_data.drivers.reader_process import READER_PRIORITY, ReaderHost, ReaderProcess, RemoteFake, resolve_factory
from tasa_data.recorders.camera import CameraConfig, CameraError, CameraFrame

__all__ = ["FAKE_CAMERA", "OPENCV_CAMERA", "CameraProcess"]

log = logging.getLogger(__name__)

FAKE_CAMERA = "tasa_data.recorders.camera:FakeCamera"
OPENCV_CAMERA = "tasa_data.recorders.camera:OpenCVCameraAdapter"
# The proxy's slots: the newest image, and its frame counter (published first, with the same time stamp).
_IMAGE, _INDEX = "image", "index"


class _CameraHost(ReaderHost):
    """The child's side: the camera, with a frame listener that copies each frame into shared memory."""

    def __init__(self, board: SampleBoard, factory: str, config: CameraConfig, is_fake: bool) -> None:
        super().__init__(board)
        self.factory, self.config, self.is_fake = factory, config, is_fake
        self.camera: Any = None
        self._index = np.zeros(1, dtype=np.int64)
        self._shape = (config.height, config.width, 3)
        self.bad_frames = 0

    def start(self) -> dict[str, Any]:
        camera = resolve_factory(self.factory)(self.config)
        camera.add_frame_listener(self._on_frame)
        camera.connect()
        self.camera = camera
        if self.is_fake:
            self.fake = camera
        return {}

    def _on_frame(self, frame: CameraFrame) -> None:
        if frame.image.shape != self._shape:
            self.bad_frames += 1
            if self.bad_frames == 1:
                log.error(
                    "camera %s gives frames of shape %s, not the configured %s: they are not recorded; set the "
                    "camera's width and height to what it delivers",
                    self.config.name,
                    frame.image.shape,
                    self._shape,
                )
            return
        self._index[0] = frame.index
        self.board.publish(_INDEX, self._index, frame.timestamp_ns)
        self.board.publish(_IMAGE, frame.image, frame.timestamp_ns)
        self.publish(frame.image, frame.timestamp_ns)

    def _publish_latest(self) -> None:
        frame = None if self.camera is None else self.camera.latest()
        if frame is not None:
            self._on_frame(frame)

    def stop(self) -> None:
        if self.camera is not None:
            self.camera.disconnect()

    def error(self) -> BaseException | None:
        return None if self.camera is None else self.camera.error()

    def connected(self) -> bool:
        return self.camera is not None

    def op_health(self) -> dict[str, Any]:
        out = dict(self.camera.health()) if self.camera is not None else {}
        out["bad_frames"] = self.bad_frames
        return out

    def op_error(self) -> BaseException | None:
        return self.error()


class CameraProcess:
    """A camera read in a process of its own; the recorder's camera interface (see the module docstring)."""

    def __init__(
        self, config: CameraConfig, factory: str = OPENCV_CAMERA, realtime_priority: int = READER_PRIORITY
    ) -> None:
        self.config = config.validate()
        self.factory = factory
        where = f'camera "{self.config.name}"' + (" (fake)" if factory == FAKE_CAMERA else "")
        shape = (self.config.height, self.config.width, 3)
        slots = [SlotSpec(_IMAGE, shape, "uint8"), SlotSpec(_INDEX, (1,), "int64")]
        self._proc = ReaderProcess("camera-reader", f"{__name__}:_CameraHost", slots, where, CameraError,
                                   realtime_priority)  # fmt: skip
        self._index = np.zeros(1, dtype=np.int64)
        self._connected = False
        self._error: BaseException | None = None
        self._last: CameraFrame | None = None
        self._last_health: dict[str, Any] = {}

    # ----- lifecycle -----
    def connect(self) -> CameraProcess:
        """Start the reader process and open the camera there (raises the camera's error if it does not open)."""
        if not self._connected:
            self._error, self._last = None, None
            timeout = max(10.0, 2 * self.config.warmup_s + 10.0)
            self._proc.start((self.factory, self.config, self.factory == FAKE_CAMERA), timeout_s=timeout)
            self._connected = True
        return self

    def disconnect(self) -> None:
        """Stop the reader process (idempotent); the last frame stays readable."""
        if self._connected:
            self._last = self.latest()
            self._connected = False
        self._proc.stop()

    def __enter__(self) -> CameraProcess:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    @property
    def is_connected(self) -> bool:
        return self._connected and self._proc.exit_code() is None

    @property
    def reader_pid(self) -> int | None:
        return self._proc.pid

    def remote_fake(self) -> RemoteFake:
        """The fake camera in the reader process (`stall`, `timestamp_of`), for tests and fault injection."""
        return RemoteFake(self._proc, "fake camera")

    def publish_into(self, board: SampleBoard, slot: str) -> None:
        """Publish each new frame's image into `board`'s `slot` (H x W x 3 uint8), from the reader process."""
        self._proc.publish_into(board, slot)

    def stop_publishing(self, slot: str) -> None:
        if self._connected and self._proc.exit_code() is None:
            self._proc.request("stop_publishing", slot)

    # ----- frames -----
    def latest(self) -> CameraFrame | None:
        """The newest frame (a new array each call), or None before the first."""
        board = self._proc.board
        if board is None:
            return self._last
        spec = board.spec(_IMAGE)
        for _ in range(3):  # the counter and the image carry one time stamp: retry if a frame landed between reads
            image = np.empty(spec.shape, dtype=np.uint8)
            ts = board.read_into(_IMAGE, image)
            if ts == 0:
                return None
            if board.read_into(_INDEX, self._index) == ts:
                return CameraFrame(image, ts, int(self._index[0]))
        return CameraFrame(image, ts, -1)  # a camera faster than three reads: the image is whole, its counter unknown

    def error(self) -> BaseException | None:
        """The camera's fatal error, or the reader process's death (named); else None."""
        if self._error is None and self._connected:
            self._error = self._proc.failure()
        return self._error

    def health(self) -> dict[str, Any]:
        """The camera's figures (from its process), plus reader_isolation and reader_pid."""
        out: dict[str, Any] = dict(self._last_health)
        if self._connected and self._proc.exit_code() is None:
            try:
                out = self._last_health = self._proc.request("health")
            except CameraError as e:
                out = {**self._last_health, "last_problem": str(e)}
        out = dict(out)
        out["reader_isolation"] = "process"
        out["reader_pid"] = self.reader_pid
        err = self.error()
        out["error"] = None if err is None else str(err)
        return out
