"""The per-episode sidecar of a toolkit dataset: condition, split, outcome, rig, sync figures, baseline.

It lives in the dataset's meta/ folder (`meta/tasa/episodes.jsonl`, one JSON object per episode, plus
`meta/tasa/dataset.json` for the hand profile, the cameras and the format version, and
`meta/tasa/ground_truth/` for the simulated rig's ground truth). Stock lerobot tools leave it alone.
Appends are fsynced; whole rewrites go through a temporary file and an atomic rename, so a reader never
sees a half-written sidecar.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from tasa_data.datasets.tasks import OUTCOMES, SPLITS

if TYPE_CHECKING:
    from lerobot.configs.video import RGBEncoderConfig

SIDECAR_DIR = Path("meta") / "tasa"
EPISODES_FILE = SIDECAR_DIR / "episodes.jsonl"
DATASET_FILE = SIDECAR_DIR / "dataset.json"
# The durable writer's files beside the sidecar (one list, shared by the writer and the dataset editors).
WRITER_LOCK_FILE = SIDECAR_DIR / "writer.lock"
JOURNAL_DIR = SIDECAR_DIR / "journal"
GROUND_TRUTH_DIR = SIDECAR_DIR / "ground_truth"
QUARANTINE_DIR = SIDECAR_DIR / "quarantine"
FORMAT_VERSION = 1
RIGS = ("real", "sim", "fake", "import")
MAX_LINE_BYTES = 4 * 1024 * 1024


class SidecarError(ValueError):
    """The sidecar is malformed or disagrees with the dataset; the message names the file and line."""


VIDEO_NAMES = ["height", "width", "channels"]  # lerobot's axis names of an image / video feature


@dataclass(frozen=True)
class CameraSpec:
    """A camera recorded as a video feature: its name, frame size and how its video is encoded.

    Kept in `meta/tasa/dataset.json` under `cameras`, so a crash replay re-encodes with the same settings.
    codec: an encoder lerobot accepts (`h264` is fast on a small CPU; `libsvtav1` is lerobot's default).
    """

    name: str = "front"
    height: int = 240
    width: int = 320
    codec: str = "h264"
    crf: int | None = 23
    preset: str | None = "veryfast"
    gop: int | None = 2
    channels: int = 3

    @property
    def feature_key(self) -> str:
        return f"observation.images.{self.name}"

    @property
    def stream(self) -> str:
        """The synchronizer stream (and the sidecar's sync statistics key) of this camera."""
        return f"camera_{self.name}"

    @property
    def timing_key(self) -> str:
        """The int64 column with the monotonic ns time of the camera frame used for each tick."""
        return f"timing.{self.stream}_ns"

    def features(self) -> dict[str, dict[str, Any]]:
        """The LeRobot features this camera adds: the video and the frame-time column."""
        return {
            self.feature_key: {
                "dtype": "video",
                "shape": (self.height, self.width, self.channels),
                "names": list(VIDEO_NAMES),
            },
            self.timing_key: {"dtype": "int64", "shape": (1,), "names": None},
        }

    def encoder_config(self) -> RGBEncoderConfig:
        """lerobot's encoder settings for this camera (imports lerobot: call off the real-time threads)."""
        from lerobot.configs.video import RGBEncoderConfig

        kwargs: dict[str, Any] = {"vcodec": self.codec, "pix_fmt": "yuv420p", "g": self.gop, "crf": self.crf}
        if self.preset is not None:
            kwargs["preset"] = self.preset
        return RGBEncoderConfig(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Any) -> CameraSpec:
        if not isinstance(d, dict):
            raise SidecarError(f"a camera entry must be a JSON object, got {type(d).__name__}")
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise SidecarError(f"unknown camera keys {sorted(unknown)}")
        try:
            spec = cls(**d)
        except TypeError as e:
            raise SidecarError(f"bad camera entry: {e}") from None
        if not spec.name or not spec.name.replace("_", "").isalnum():
            raise SidecarError(f"camera name {spec.name!r} must be letters, digits and underscores")
        if spec.height <= 0 or spec.width <= 0:
            raise SidecarError(f"camera {spec.name!r}: frame size {spec.width}x{spec.height} must be positive")
        return spec


def cameras_of(dataset_info: dict[str, Any]) -> list[CameraSpec]:
    """The cameras stored in a dataset.json dict ([] for a camera-less dataset)."""
    return [CameraSpec.from_dict(c) for c in dataset_info.get("cameras") or []]


@dataclass
class EpisodeRecord:
    """What the toolkit knows about one episode beyond LeRobot's own metadata."""

    episode_index: int
    task: str
    condition: dict[str, Any] = field(default_factory=dict)
    split: str = "train"
    outcome: str = "unlabelled"
    rig: str = "sim"
    length: int = 0
    recorded_at: str = ""  # ISO 8601, UTC
    calibration_id: str | None = None
    # tick/late/stale counts, sample ages; "quality": the recorder's quality gate (degraded, problems, per stream)
    sync: dict[str, Any] = field(default_factory=dict)
    baseline: list[float] | None = None  # raw tactile baseline (tips x taxels x axes, flattened)
    extra: dict[str, Any] = field(default_factory=dict)  # attempt, seed; "fault" / "degraded": why it was kept

    def validate(self) -> EpisodeRecord:
        if not isinstance(self.episode_index, int) or isinstance(self.episode_index, bool) or self.episode_index < 0:
            raise SidecarError(f"episode_index must be a non-negative integer, got {self.episode_index!r}")
        if not isinstance(self.task, str) or not self.task:
            raise SidecarError(f"episode {self.episode_index}: task must be a non-empty string")
        if self.split not in SPLITS:
            raise SidecarError(f"episode {self.episode_index}: split {self.split!r} not in {SPLITS}")
        if self.outcome not in OUTCOMES:
            raise SidecarError(f"episode {self.episode_index}: outcome {self.outcome!r} not in {OUTCOMES}")
        if self.rig not in RIGS:
            raise SidecarError(f"episode {self.episode_index}: rig {self.rig!r} not in {RIGS}")
        if not isinstance(self.length, int) or isinstance(self.length, bool) or self.length < 0:
            raise SidecarError(f"episode {self.episode_index}: length must be a non-negative integer")
        for name in ("condition", "sync", "extra"):
            if not isinstance(getattr(self, name), dict):
                raise SidecarError(f"episode {self.episode_index}: {name} must be an object")
        if self.baseline is not None:
            if not isinstance(self.baseline, list) or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in self.baseline
            ):
                raise SidecarError(f"episode {self.episode_index}: baseline must be a list of finite numbers")
        if self.calibration_id is not None and not isinstance(self.calibration_id, str):
            raise SidecarError(f"episode {self.episode_index}: calibration_id must be a string")
        return self

    def to_json(self) -> str:
        return json.dumps(asdict(self), separators=(",", ":"), allow_nan=False)

    @classmethod
    def from_obj(cls, obj: Any) -> EpisodeRecord:
        if not isinstance(obj, dict):
            raise SidecarError(f"an episode record must be a JSON object, got {type(obj).__name__}")
        known = set(cls.__dataclass_fields__)
        unknown = set(obj) - known
        if unknown:
            raise SidecarError(f"unknown episode record keys {sorted(unknown)}")
        if "episode_index" not in obj or "task" not in obj:
            raise SidecarError("an episode record needs episode_index and task")
        try:
            rec = cls(**obj)
        except TypeError as e:
            raise SidecarError(f"bad episode record: {e}") from None
        return rec.validate()


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed (JSON numbers must be finite)")


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise SidecarError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start}): the file is damaged") from None


def episodes_path(root: str | Path) -> Path:
    return Path(root) / EPISODES_FILE


def parse_episodes(text: str, source: str = "sidecar") -> list[EpisodeRecord]:
    """Parse sidecar text; raises SidecarError naming the line. A torn last line (crash) is an error too."""
    records: list[EpisodeRecord] = []
    seen: set[int] = set()
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        if len(line) > MAX_LINE_BYTES:
            raise SidecarError(f"{source} line {n}: record larger than {MAX_LINE_BYTES} bytes")
        try:
            obj = json.loads(line, parse_constant=_reject_constant)
        except (json.JSONDecodeError, RecursionError, ValueError) as e:
            raise SidecarError(f"{source} line {n}: not valid JSON ({e})") from None
        try:
            rec = EpisodeRecord.from_obj(obj)
        except SidecarError as e:
            raise SidecarError(f"{source} line {n}: {e}") from None
        if rec.episode_index in seen:
            raise SidecarError(f"{source} line {n}: episode {rec.episode_index} appears twice")
        seen.add(rec.episode_index)
        records.append(rec)
    return sorted(records, key=lambda r: r.episode_index)


def read_episodes(root: str | Path) -> list[EpisodeRecord]:
    """All episode records of a dataset, sorted by episode index ([] when the dataset has no sidecar)."""
    path = episodes_path(root)
    if not path.exists():
        return []
    return parse_episodes(_read_text(path), source=str(path))


def fsync_dir(path: Path) -> None:
    """fsync a directory so a rename or new file in it survives a power cut (best effort)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def append_episode(root: str | Path, record: EpisodeRecord) -> None:
    """Append one record durably (fsync); refuses an episode index already present."""
    record.validate()
    existing = {r.episode_index for r in read_episodes(root)}
    if record.episode_index in existing:
        raise SidecarError(f"episode {record.episode_index} is already in the sidecar of {root}")
    path = episodes_path(root)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as f:
        f.write(record.to_json() + "\n")
        f.flush()
        os.fsync(f.fileno())
    fsync_dir(path.parent)


def atomic_write_text(path: Path, text: str) -> None:
    """Write a file so that readers see the old or the new content, never a mix."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def write_episodes(root: str | Path, records: list[EpisodeRecord]) -> None:
    """Replace the whole episode sidecar atomically."""
    for r in records:
        r.validate()
    ordered = sorted(records, key=lambda r: r.episode_index)
    indices = [r.episode_index for r in ordered]
    if len(set(indices)) != len(indices):
        raise SidecarError("write_episodes got the same episode index twice")
    atomic_write_text(episodes_path(root), "".join(r.to_json() + "\n" for r in ordered))


def read_dataset_info(root: str | Path) -> dict[str, Any]:
    """The dataset-level sidecar (hand profile, format version, rig); {} when absent."""
    path = Path(root) / DATASET_FILE
    if not path.exists():
        return {}
    try:
        obj = json.loads(_read_text(path), parse_constant=_reject_constant)
    except (json.JSONDecodeError, ValueError) as e:
        raise SidecarError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(obj, dict):
        raise SidecarError(f"{path}: must hold a JSON object")
    return obj


def ground_truth_path(root: str | Path, episode_index: int) -> Path:
    """Where an episode's ground truth arrays (simulated rig only) are kept."""
    return Path(root) / GROUND_TRUTH_DIR / f"episode_{episode_index:06d}.npz"


def load_ground_truth(root: str | Path, episode_index: int) -> dict[str, NDArray[Any]]:
    """An episode's ground truth arrays ({} when it has none); never unpickles."""
    path = ground_truth_path(root, episode_index)
    if not path.exists():
        return {}
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def write_dataset_info(root: str | Path, info: dict[str, Any]) -> None:
    info = {"format_version": FORMAT_VERSION, **info}
    atomic_write_text(Path(root) / DATASET_FILE, json.dumps(info, indent=2, allow_nan=False) + "\n")
