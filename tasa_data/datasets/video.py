"""Camera video of a toolkit dataset: one episode's frames encoded into its own mp4 with lerobot's streaming
encoder (published whole or not at all), the video statistics, and where the mp4 files are."""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tasa_data.datasets import durable, sidecar
from tasa_data.datasets.errors import DatasetWriterError
from tasa_data.datasets.sidecar import CameraSpec

_VIDEO_FILE_RE = re.compile(r"^file-(\d+)\.mp4$")
_CHUNK_RE = re.compile(r"^chunk-(\d+)$")


def warm_imports() -> None:
    """Import the encoder now (not on the writer thread during an episode) and quiet FFmpeg's own log."""
    import av
    from lerobot.datasets import video_utils  # noqa: F401

    # FFmpeg's own log prints every encoder's statistics to stderr at INFO (lerobot's encoder hands logging
    # back to it after each video); keep its warnings and errors only.
    av.logging.set_libav_level(av.logging.WARNING)


def info_video_keys(root: Path) -> list[str]:
    """The video features named in the dataset's meta/info.json ([] when it cannot be read)."""
    try:
        features = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8")).get("features", {})
    except (OSError, json.JSONDecodeError):
        return []
    return [k for k, ft in features.items() if isinstance(ft, dict) and ft.get("dtype") == "video"]


def camera_specs_for(root: Path, features: Mapping[str, Any]) -> dict[str, CameraSpec]:
    """Each video feature's camera (name, size, encoder) from meta/tasa/dataset.json, defaults otherwise."""
    try:
        known = {c.feature_key: c for c in sidecar.cameras_of(sidecar.read_dataset_info(root))}
    except sidecar.SidecarError:
        known = {}
    out = {}
    for key, ft in features.items():
        if ft.get("dtype") != "video":
            continue
        if key in known:
            out[key] = known[key]
        else:  # a video feature the toolkit did not record: encode with the defaults at its size
            height, width = int(ft["shape"][0]), int(ft["shape"][1])
            out[key] = CameraSpec(name=key.rsplit(".", 1)[-1], height=height, width=width)
    return out


def video_path(root: Path, key: str, chunk: int, file: int) -> Path:
    """Where the mp4 of video feature `key` at (chunk, file) lives, in lerobot's layout."""
    from lerobot.datasets.utils import DEFAULT_VIDEO_PATH

    return root / str(DEFAULT_VIDEO_PATH).format(video_key=key, chunk_index=chunk, file_index=file)


def video_files(root: Path) -> list[tuple[str, int, int, Path]]:
    """(video key, chunk, file, path) of every published mp4 under videos/ (temporary files excluded)."""
    base = root / "videos"
    if not base.is_dir():
        return []
    out = []
    for p in sorted(base.glob("*/*/*.mp4")):
        if p.name.startswith(".") or p.parent.parent.name.startswith("."):
            continue
        mc, mf = _CHUNK_RE.match(p.parent.name), _VIDEO_FILE_RE.match(p.name)
        out.append((p.parent.parent.name, int(mc.group(1)) if mc else -1, int(mf.group(1)) if mf else -1, p))
    return out


def encode_episode_video(
    frames: NDArray[np.uint8], path: Path, fps: int, spec: CameraSpec, staging_dir: Path | None = None
) -> dict[str, NDArray[Any]]:
    """Encode one episode's frames (T, H, W, 3 uint8) into `path` with lerobot's streaming encoder; returns the
    episode's video statistics as lerobot stores them (per channel, in [0, 1]).

    The mp4 is encoded in `staging_dir` (by default the dataset's `durable.encoder_staging_dir`, in
    `meta/tasa/staging/`), fsynced and renamed into place, so `path` holds a whole video or nothing. Runs on
    the writer thread (PyAV releases the GIL while it encodes).
    """
    from lerobot.datasets.video_utils import StreamingVideoEncoder

    if staging_dir is not None:
        tmp_dir = staging_dir
    elif path.parents[2].name == "videos":  # inside a dataset: its staging folder, never under videos/
        tmp_dir = durable.encoder_staging_dir(path.parents[3])
    else:
        tmp_dir = path.parents[2] / durable.staging_name("encode")
    tmp_dir.mkdir(parents=True, exist_ok=True)
    key = path.parents[1].name
    # An unbounded queue: lerobot's encoder drops frames when its queue is full; here every frame is kept.
    encoder = StreamingVideoEncoder(fps=fps, rgb_encoder=spec.encoder_config(), queue_maxsize=0)
    try:
        encoder.start_episode([key], tmp_dir)
        for frame in frames:
            encoder.feed_frame(key, frame)
        mp4, raw_stats = encoder.finish_episode()[key]
        if not mp4.exists() or mp4.stat().st_size == 0:
            raise DatasetWriterError(f"video encoding of {key} gave no file: check the codec {spec.codec!r}")
        path.parent.mkdir(parents=True, exist_ok=True)
        durable.publish(mp4, path)
    finally:
        encoder.close()
        shutil.rmtree(tmp_dir, ignore_errors=True)
    if raw_stats is not None:  # lerobot's own conversion of its running statistics (channels, then [0, 1])
        return {
            k: v if k == "count" else np.squeeze(np.asarray(v).reshape(1, -1, 1, 1) / 255.0, axis=0)
            for k, v in raw_stats.items()
        }
    return _video_stats(frames)


def _video_stats(frames: NDArray[np.uint8]) -> dict[str, NDArray[Any]]:
    """Per-channel statistics of sampled frames, as lerobot computes them for an image feature."""
    from lerobot.datasets.compute_stats import auto_downsample_height_width, get_feature_stats, sample_indices

    images = np.stack([auto_downsample_height_width(frames[i].transpose(2, 0, 1)) for i in sample_indices(len(frames))])
    stats = get_feature_stats(images, axis=(0, 2, 3), keepdims=True)
    return {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in stats.items()}
