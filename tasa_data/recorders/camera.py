"""The rig's optional webcam: its config, a deterministic fake camera, and the adapter to lerobot's OpenCV camera.

Both camera classes have the small interface the recorder uses, as the drivers do: `connect()`,
`disconnect()`, `with camera:`, `latest() -> CameraFrame | None` (the newest frame, uint8 H x W x 3, with
the monotonic ns time it arrived), `error()` and `health()`. Each keeps the latest frame on its own
thread (`camera-fake` / `camera-reader`), and makes a new array per frame, so the 10 Hz tick keeps a frame
by reference without copying it. lerobot (and OpenCV) are imported only when a real camera is built.

Frame listeners (`add_frame_listener`) are called on the capture thread with each new frame, in order,
right after it is stored (e.g. to copy it into shared memory for a tick process). A listener that raises
is counted (`health()["listener_errors"]`, first message in `health()["listener_error"]`, logged once)
and never stops the capture.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from tasa_data.datasets.sidecar import CameraSpec
from tasa_data.drivers.errors import DeviceNotFoundError, DriverError
from tasa_data.drivers.listeners import Listeners

log = logging.getLogger(__name__)

NS = 1_000_000_000
COUNTER_BITS = 16  # the fake draws its frame counter as this many black/white blocks along the top


class CameraError(DriverError):
    """The camera could not be opened or stopped delivering frames; the message says what to check."""


@dataclass
class CameraConfig:
    """A camera recorded with the episodes (the `devices.camera.config` section of a rig file)."""

    # Name of the video feature: observation.images.<name>.
    name: str = CameraSpec.name
    # OpenCV camera index (0, 1, ...) or device path (/dev/video0, /dev/v4l/by-id/...).
    index_or_path: int | str = 0
    # Capture rate asked of the camera (Hz); each 10 Hz tick keeps the newest frame.
    fps: int = 30
    # Frame size (pixels). 320x240 costs 230 kB per recorded frame in the crash journal (see docs/recording.md).
    width: int = CameraSpec.width
    height: int = CameraSpec.height
    # Capture format asked of the camera, e.g. MJPG for USB cameras that only reach 30 fps compressed.
    fourcc: str | None = None
    # Seconds of frames read at connect before recording may start (auto exposure settles).
    warmup_s: float = 1.0
    # Video encoder: h264 is fast on a small CPU; libsvtav1 is lerobot's default (smaller files, slower).
    codec: str = CameraSpec.codec
    # Encoder quality (lower: better and bigger) and speed preset; None leaves the codec's default.
    crf: int | None = CameraSpec.crf
    preset: str | None = CameraSpec.preset
    # Keyframe interval (frames); lerobot's default 2 keeps random access to any frame fast.
    gop: int | None = CameraSpec.gop
    # A camera that delivers no frame for this long reports an error (s).
    read_timeout_s: float = 2.0

    def spec(self) -> CameraSpec:
        """What the dataset writer needs to know: name, size and encoder settings."""
        return CameraSpec(
            name=self.name,
            height=int(self.height),
            width=int(self.width),
            codec=self.codec,
            crf=self.crf,
            preset=self.preset,
            gop=self.gop,
        )

    def validate(self) -> CameraConfig:
        try:
            CameraSpec.from_dict(self.spec().to_dict())
        except ValueError as e:
            raise CameraError(f"devices.camera.config: {e}") from None
        if not self.fps > 0:
            raise CameraError(f"devices.camera.config.fps must be positive, got {self.fps}")
        return self


@dataclass(frozen=True)
class CameraFrame:
    """One camera frame: the image (uint8 H x W x 3, RGB), when it arrived (monotonic ns), its counter."""

    image: np.ndarray
    timestamp_ns: int
    index: int


class _FrameKeeper:
    """The latest frame, arrival times, a fatal error and the frame listeners: the state both cameras share."""

    def __init__(self, what: str = "camera", history: int = 4096) -> None:
        self.frame: CameraFrame | None = None
        self.times: collections.deque[int] = collections.deque(maxlen=64)
        self.history: collections.deque[tuple[int, int]] = collections.deque(maxlen=history)
        self.fatal: BaseException | None = None
        self.timeouts = 0
        self.listeners = Listeners(lambda: what, "frame")

    def keep(self, image: np.ndarray, index: int) -> CameraFrame:
        frame = CameraFrame(image, time.monotonic_ns(), index)
        self.frame = frame  # one reference assignment: readers see the old or the new frame whole
        self.times.append(frame.timestamp_ns)
        self.history.append((index, frame.timestamp_ns))
        if self.listeners.fns:
            self.listeners.notify(frame)
        return frame

    def health(self) -> dict[str, Any]:
        times = list(self.times)
        span_s = (times[-1] - times[0]) / NS if len(times) > 1 else 0.0
        frame = self.frame
        return {
            "rate_hz": (len(times) - 1) / span_s if span_s > 0 else 0.0,
            "age_s": None if frame is None else (time.monotonic_ns() - frame.timestamp_ns) / NS,
            "frames": 0 if frame is None else frame.index + 1,
            "timeouts": self.timeouts,
            "error": None if self.fatal is None else str(self.fatal),
            **self.listeners.health(),
        }


# ----------------------------------------------------------------------------------------------------------
# the fake: a moving pattern with the frame counter drawn in
# ----------------------------------------------------------------------------------------------------------


def render_fake_frame(index: int, height: int, width: int) -> np.ndarray:
    """Frame `index` of the fake camera: a gradient that moves with the counter, the counter drawn in binary.

    The top sixth of the image holds `COUNTER_BITS` blocks, most significant first, white for 1 and black for
    0: big enough to survive lossy video compression, so a decoded frame tells which fake frame it was.
    """
    x = (np.arange(width, dtype=np.int32) * 255 // max(width - 1, 1) + 8 * index) % 256
    y = (np.arange(height, dtype=np.int32) * 255 // max(height - 1, 1) + 3 * index) % 256
    img = np.empty((height, width, 3), dtype=np.uint8)
    img[:, :, 0] = x[None, :]
    img[:, :, 1] = y[:, None]
    img[:, :, 2] = 128
    band = max(height // 6, 1)
    for bit in range(COUNTER_BITS):
        lo, hi = bit * width // COUNTER_BITS, (bit + 1) * width // COUNTER_BITS
        img[:band, lo:hi] = 255 if (index >> (COUNTER_BITS - 1 - bit)) & 1 else 0
    return img


def read_fake_counter(image: np.ndarray) -> int:
    """The counter drawn into a fake frame (uint8 H x W x 3, or float in [0, 1], or C x H x W)."""
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 3 and img.shape[0] == 3 and img.shape[-1] != 3:
        img = img.transpose(1, 2, 0)
    if img.max() <= 1.0:
        img = img * 255.0
    height, width = img.shape[:2]
    band = max(height // 6, 1)
    value = 0
    for bit in range(COUNTER_BITS):
        lo, hi = bit * width // COUNTER_BITS, (bit + 1) * width // COUNTER_BITS
        # The middle of each block: away from the edges that compression smears.
        pad_x, pad_y = max((hi - lo) // 4, 0), max(band // 4, 0)
        block = img[pad_y : band - pad_y, lo + pad_x : hi - pad_x]
        value = (value << 1) | int(block.mean() > 127.5)
    return value


class FakeCamera:
    """A camera that makes deterministic frames at the configured rate and size (tests, `--rig fake/sim`).

    Frame k is `render_fake_frame(k, height, width)`; `timestamp_of(k)` says when frame k arrived, so a test
    can tell which frame the recorder kept at each tick. `stall(seconds)` stops new frames for a while.
    """

    def __init__(self, config: CameraConfig | None = None) -> None:
        self.config = (config or CameraConfig()).validate()
        self._keeper = _FrameKeeper(f'fake camera "{self.config.name}"')
        self._stop = threading.Event()
        self._stall_until_ns = 0
        self._thread: threading.Thread | None = None

    def connect(self) -> FakeCamera:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="camera-fake", daemon=True)
            self._thread.start()
        return self

    def disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._thread = None

    def __enter__(self) -> FakeCamera:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    @property
    def is_connected(self) -> bool:
        return self._thread is not None

    def _run(self) -> None:
        cfg = self.config
        period = round(NS / cfg.fps)
        t0 = time.monotonic_ns()
        k = 0  # the frame counter: one per frame delivered
        slot = 0
        while not self._stop.is_set():
            deadline = t0 + slot * period
            wait = deadline - time.monotonic_ns()
            if wait > 0 and self._stop.wait(wait / NS):
                return
            slot += 1
            now = time.monotonic_ns()
            if now < self._stall_until_ns:
                continue
            # Like a real camera, a late frame is not made up: skip to the next slot in the future.
            slot = max(slot, (now - t0) // period + 1)
            self._keeper.keep(render_fake_frame(k, cfg.height, cfg.width), k)
            k += 1

    def stall(self, seconds: float) -> None:
        """Deliver no frame for `seconds` (a USB camera that hangs)."""
        self._stall_until_ns = time.monotonic_ns() + int(seconds * NS)

    def latest(self) -> CameraFrame | None:
        return self._keeper.frame

    def add_frame_listener(self, fn: Callable[[CameraFrame], None]) -> None:
        """Call fn(frame) on the capture thread right after each new frame is stored (the frame latest() gives).

        Listeners run in the order added and must be quick (they delay the next frame); one that raises is
        counted in health()["listener_errors"] and logged once, never stopping the capture.
        """
        self._keeper.listeners.add(fn)

    def remove_frame_listener(self, fn: Callable[[CameraFrame], None]) -> None:
        """Stop calling fn (its earliest registration); a no-op if it is not registered."""
        self._keeper.listeners.remove(fn)

    def timestamp_of(self, index: int) -> int | None:
        """When frame `index` arrived (monotonic ns), while it is among the last few thousand frames."""
        for i, ts in reversed(list(self._keeper.history)):  # a snapshot: the camera thread keeps appending
            if i == index:
                return ts
            if i < index:
                return None
        return None

    def render(self, index: int) -> np.ndarray:
        return render_fake_frame(index, self.config.height, self.config.width)

    def error(self) -> BaseException | None:
        return self._keeper.fatal

    def health(self) -> dict[str, Any]:
        return self._keeper.health()


# ----------------------------------------------------------------------------------------------------------
# the real camera: lerobot's OpenCVCamera behind the same interface
# ----------------------------------------------------------------------------------------------------------


def _describe(cfg: CameraConfig) -> str:
    where = f"index {cfg.index_or_path}" if isinstance(cfg.index_or_path, int) else f"path {cfg.index_or_path}"
    return f'camera "{cfg.name}" at {where}'


class OpenCVCameraAdapter:
    """A lerobot camera (OpenCVCamera by default) read on the `camera-reader` thread.

    camera: the transport seam, any object with lerobot Camera's `connect(warmup)`, `async_read(timeout_ms)`
    and `disconnect()`; built from the config (lerobot's OpenCVCameraConfig) when None.
    """

    def __init__(self, config: CameraConfig, camera: Any = None) -> None:
        self.config = config.validate()
        self._camera = camera
        self._keeper = _FrameKeeper(_describe(self.config))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _build(self) -> Any:
        from lerobot.cameras.opencv import OpenCVCamera, OpenCVCameraConfig

        cfg = self.config
        source = cfg.index_or_path
        if isinstance(source, str) and source.isdigit():
            source = int(source)
        return OpenCVCamera(
            OpenCVCameraConfig(
                index_or_path=source,
                fps=cfg.fps,
                width=cfg.width,
                height=cfg.height,
                fourcc=cfg.fourcc,
                warmup_s=cfg.warmup_s,
            )
        )

    def connect(self) -> OpenCVCameraAdapter:
        cfg = self.config
        hint = (
            "check that it is plugged in, that the index/path is right (`lerobot-find-cameras opencv` lists "
            f"them), that no other program holds it, and that it supports {cfg.width}x{cfg.height} at {cfg.fps} fps"
        )
        try:
            if self._camera is None:
                self._camera = self._build()
            self._camera.connect(warmup=cfg.warmup_s > 0)
        except ImportError as e:
            raise CameraError(f"{_describe(cfg)}: lerobot's OpenCV camera is not importable ({e})") from e
        except Exception as e:
            raise DeviceNotFoundError(f"{_describe(cfg)} did not open ({e}): {hint}") from e
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="camera-reader", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        cfg = self.config
        k = 0
        last_ok = time.monotonic()
        expected = (cfg.height, cfg.width, 3)
        while not self._stop.is_set():
            try:
                image = self._camera.async_read(timeout_ms=max(200.0, 2000.0 / cfg.fps))
            except TimeoutError:
                self._keeper.timeouts += 1
                if time.monotonic() - last_ok > cfg.read_timeout_s:
                    self._keeper.fatal = CameraError(
                        f"{_describe(cfg)} delivered no frame for {cfg.read_timeout_s:g} s: check its cable / USB hub"
                    )
                    return
                continue
            except Exception as e:
                if self._stop.is_set():
                    return
                self._keeper.fatal = CameraError(f"{_describe(cfg)} failed: {e}: check its cable / USB hub")
                return
            image = np.asarray(image)
            if image.shape != expected or image.dtype != np.uint8:
                self._keeper.fatal = CameraError(
                    f"{_describe(cfg)} delivers {image.dtype} frames of {image.shape}, the rig config asks "
                    f"{expected} uint8: set devices.camera.config.width/height to a mode the camera supports"
                )
                return
            last_ok = time.monotonic()
            self._keeper.keep(image, k)
            k += 1

    def disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._camera is not None:
            with contextlib.suppress(Exception):
                self._camera.disconnect()

    def __enter__(self) -> OpenCVCameraAdapter:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def add_frame_listener(self, fn: Callable[[CameraFrame], None]) -> None:
        """Call fn(frame) on the capture thread right after each new frame is stored (the frame latest() gives).

        Listeners run in the order added and must be quick (they delay the next frame); one that raises is
        counted in health()["listener_errors"] and logged once, never stopping the capture.
        """
        self._keeper.listeners.add(fn)

    def remove_frame_listener(self, fn: Callable[[CameraFrame], None]) -> None:
        """Stop calling fn (its earliest registration); a no-op if it is not registered."""
        self._keeper.listeners.remove(fn)

    def latest(self) -> CameraFrame | None:
        return self._keeper.frame

    def error(self) -> BaseException | None:
        return self._keeper.fatal

    def health(self) -> dict[str, Any]:
        return self._keeper.health()
