"""Datasets as [N, T, D] arrays: read a toolkit dataset's frames, export them to .npz (with min-max bounds), and back.

The lab's predictive-learning library (and plain numpy users) train on arrays shaped [episodes, steps, dims]
with per-dimension min-max bounds stored beside them (shape [2, D]: row 0 the minimum, row 1 the maximum).
`export_npz` writes one .npz with every feature of the dataset contract as [N, T, *shape], episodes shorter
than the longest padded by repeating their last frame (`lengths` and `mask` say which steps are real), the
bounds computed over real steps only, the sidecar and dataset metadata as JSON text, and the simulated rig's
ground truth (`ground_truth.<episode_index>.<name>`). Nothing in it needs pickle: it is written and read with
`allow_pickle=False`. `import_npz` turns such a file back into a toolkit dataset, frame for frame.
`read_frames` / `write_dataset` are the frame-level reader and writer the other dataset tools (resample,
import) share.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from tasa_data.datasets import sidecar
from tasa_data.datasets.atomic import (
    DatasetEditError,
    Verification,
    checked_records,
    dataset_profile,
    dataset_task,
    read_info,
)
from tasa_data.hand import HandProfile

if TYPE_CHECKING:
    import pyarrow as pa

log = logging.getLogger(__name__)

# Columns lerobot adds to every dataset; everything else in info.json's features is the toolkit's contract.
LEROBOT_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
NPZ_FORMAT = "tasa-npz-1"
# An episode's ground truth array in an exported .npz: "ground_truth.<episode_index>.<name>".
GROUND_TRUTH_PREFIX = "ground_truth."


def contract_features(info: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The dataset's own features (from meta/info.json) in the form `LeRobotDataset.create` accepts."""
    out = {}
    for key, spec in info.get("features", {}).items():
        if key in LEROBOT_COLUMNS:
            continue
        out[key] = {"dtype": spec["dtype"], "shape": tuple(spec["shape"]), "names": spec.get("names")}
    return out


def _column(table: pa.Table, key: str, shape: tuple[int, ...], dtype: str) -> NDArray[Any]:
    import pyarrow as pa
    import pyarrow.compute as pc

    col = table.column(key).combine_chunks()
    values = col
    depth = 0
    while (
        pa.types.is_list(values.type) or pa.types.is_fixed_size_list(values.type) or pa.types.is_large_list(values.type)
    ):
        values = pc.list_flatten(values)
        depth += 1
    arr: NDArray[Any] = values.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
    if depth == 0 and shape == (1,):
        return arr.reshape(len(col), 1)
    return arr.reshape((len(col), *shape))


@dataclass
class EpisodeFrames:
    """One episode's frames: feature key -> (T, ...) array, and its task string."""

    episode_index: int
    task: str
    arrays: dict[str, NDArray[Any]]
    ground_truth: dict[str, NDArray[Any]] = field(default_factory=dict)  # simulated rig only

    @property
    def length(self) -> int:
        return len(next(iter(self.arrays.values()))) if self.arrays else 0

    def frames(self) -> dict[str, Any]:
        """The mapping `DatasetWriter.write_episode` takes: each key to (T, ...) arrays, and "task"."""
        return {**self.arrays, "task": self.task}


def read_frames(root: str | Path, episodes: Iterable[int] | None = None) -> list[EpisodeFrames]:
    """Every (or the chosen) episode's frames, read straight from the parquet files (no lerobot, fast)."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    info = read_info(root)
    features = contract_features(info)
    paths = sorted((root / "data").glob("*/*.parquet"))
    if not paths:
        raise DatasetEditError(f"{root}/data holds no parquet files: is this a finished dataset? try repair")
    table = pa.concat_tables([pq.read_table(p) for p in paths])
    order = np.argsort(table.column("index").to_numpy(), kind="stable")
    table = table.take(pa.array(order))
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    task_of_index = {int(i): str(name) for name, i in zip(tasks.index, tasks["task_index"])}
    ep = table.column("episode_index").to_numpy()
    task_index = table.column("task_index").to_numpy()
    columns = {k: _column(table, k, spec["shape"], spec["dtype"]) for k, spec in features.items()}
    wanted = None if episodes is None else set(int(e) for e in episodes)
    out = []
    for e in np.unique(ep):
        if wanted is not None and int(e) not in wanted:
            continue
        rows = np.flatnonzero(ep == e)
        out.append(
            EpisodeFrames(
                episode_index=int(e),
                task=task_of_index[int(task_index[rows[0]])],
                arrays={k: np.ascontiguousarray(v[rows]) for k, v in columns.items()},
            )
        )
    return out


# Episodes handed to the writer at once by write_dataset: as few group commits as the data files allow, and a
# bounded number of frames in memory.
BATCH_EPISODES = 64
BATCH_FRAMES = 200_000


def write_dataset(
    root: Path,
    task: str,
    fps: int,
    profile: HandProfile,
    episodes: Iterable[tuple[EpisodeFrames, sidecar.EpisodeRecord]],
    dataset_info: dict[str, Any],
) -> Verification:
    """Write a new dataset at `root` through the recorder's `DatasetWriter` in group commits, keeping the records.

    The writer assigns episode indices 0, 1, ... and the catalogue's split and its own rig; the records'
    own split, rig and labels are put back afterwards (a relabelled split survives a resample or a round
    trip). Returns what the finished dataset must hold, for `atomic.verify`.
    """
    from tasa_data.datasets.writer import DatasetWriter

    features = profile.feature_spec()
    records: list[sidecar.EpisodeRecord] = []
    n_frames = 0
    writer = None
    pending: list[tuple[EpisodeFrames, sidecar.EpisodeRecord, sidecar.EpisodeRecord]] = []
    pending_frames = 0

    def flush() -> None:
        assert writer is not None
        items = [(f.frames(), r, f.ground_truth or None) for f, r, _ in pending]
        for (f, _, wanted), index in zip(pending, writer.write_episodes(items), strict=True):
            wanted.episode_index, wanted.length = index, f.length
            records.append(wanted)
        pending.clear()

    for frames, record in episodes:
        _check_frames(frames, features)
        if writer is None:
            rig = record.rig if record.rig in sidecar.RIGS else "import"
            writer = DatasetWriter(root, task, fps=fps, profile=profile, rig=rig).open()
        pending.append((frames, record, sidecar.EpisodeRecord.from_obj(json.loads(record.to_json()))))
        pending_frames += frames.length
        n_frames += frames.length
        if len(pending) >= BATCH_EPISODES or pending_frames >= BATCH_FRAMES:
            flush()  # a few group commits per batch (DatasetWriter.write_episodes); the memory held stays bounded
            pending_frames = 0
    if writer is None:
        raise DatasetEditError("no episodes to write")
    if pending:
        flush()
    writer.close()
    sidecar.write_episodes(root, records)
    info = dict(sidecar.read_dataset_info(root))
    info.pop("format_version", None)
    info.update(dataset_info)
    info["rig"] = Counter(r.rig for r in records).most_common(1)[0][0]
    sidecar.write_dataset_info(root, info)
    return Verification(episodes=len(records), frames=n_frames, records=len(records))


def _check_frames(frames: EpisodeFrames, features: dict[str, dict[str, Any]]) -> None:
    if frames.length == 0:
        raise DatasetEditError(f"episode {frames.episode_index} has no frames: nothing to write")
    for key, spec in features.items():
        arr = frames.arrays.get(key)
        if arr is None:
            raise DatasetEditError(f"episode {frames.episode_index} lacks feature {key!r}")
        if arr.shape != (frames.length, *spec["shape"]):
            raise DatasetEditError(
                f"episode {frames.episode_index}: {key} has shape {arr.shape}, expected "
                f"({frames.length}, {', '.join(map(str, spec['shape']))})"
            )


def dataset_info_for(root: str | Path, **changes: Any) -> dict[str, Any]:
    """The source's dataset.json contents (less history) with changes, for a dataset derived from it."""
    info = dict(sidecar.read_dataset_info(root))
    info.pop("format_version", None)
    info.pop("history", None)
    info.update(changes)
    return info


# ------------------------------------------------------------------------------------------------- npz


@dataclass
class ExportSummary:
    path: Path
    episodes: int
    max_steps: int
    frames: int
    arrays: dict[str, tuple[int, ...]]


def _bounds(arr: NDArray[Any], mask: NDArray[np.bool_]) -> NDArray[np.float32]:
    valid = arr[mask]  # (frames, D)
    flat = valid.reshape(len(valid), -1)
    return np.stack([flat.min(axis=0), flat.max(axis=0)]).astype(np.float32)


def episode_arrays(
    episodes: list[EpisodeFrames], features: dict[str, dict[str, Any]]
) -> tuple[dict[str, NDArray[Any]], NDArray[np.int64]]:
    """[N, T, *shape] arrays padded by repeating each episode's last frame, and the [N] lengths."""
    lengths = np.asarray([e.length for e in episodes], dtype=np.int64)
    steps = int(lengths.max()) if len(lengths) else 0
    out: dict[str, NDArray[Any]] = {}
    for key, spec in features.items():
        arr = np.empty((len(episodes), steps, *spec["shape"]), dtype=spec["dtype"])
        for i, e in enumerate(episodes):
            src = e.arrays[key]
            arr[i, : len(src)] = src
            arr[i, len(src) :] = src[-1]
        out[key] = arr
    return out, lengths


def export_npz(root: str | Path, output: str | Path, split: str | None = None, dry_run: bool = False) -> ExportSummary:
    """Write the dataset (or one split of it) to `output` (.npz); see the module docstring for the layout."""
    root, output = Path(root), Path(output)
    if output.suffix != ".npz":
        raise DatasetEditError(f"--output {output} must end in .npz")
    info = read_info(root)
    features = contract_features(info)
    records = checked_records(root, int(info["total_episodes"]))
    chosen = [r.episode_index for r in records if split is None or r.split == split]
    if not records:
        chosen = list(range(int(info["total_episodes"])))
        if split is not None:
            raise DatasetEditError(f"{root} has no sidecar, so it has no splits: export without --split")
    if not chosen:
        raise DatasetEditError(f"{root} has no {split} episodes: nothing to export")
    episodes = read_frames(root, chosen) if not dry_run else []
    by_index = {r.episode_index: r for r in records}
    if dry_run:
        planned = [int(by_index[i].length) if by_index else 0 for i in chosen]
        return ExportSummary(output, len(chosen), max(planned, default=0), sum(planned), {})
    arrays, lengths = episode_arrays(episodes, features)
    mask = np.arange(arrays[next(iter(arrays))].shape[1])[None, :] < lengths[:, None]
    payload: dict[str, NDArray[Any]] = dict(arrays)
    for key, spec in features.items():
        if spec["dtype"].startswith("float"):
            payload[f"{key}.bounds"] = _bounds(arrays[key], mask)
    kept = [by_index[i] for i in chosen] if by_index else []
    payload.update(
        lengths=lengths,
        mask=mask,
        episode_index=np.asarray(chosen, dtype=np.int64),
        task=np.asarray([e.task for e in episodes]),
        split=np.asarray([r.split for r in kept] or [""] * len(chosen)),
        outcome=np.asarray([r.outcome for r in kept] or [""] * len(chosen)),
        condition=np.asarray([json.dumps(r.condition, sort_keys=True) for r in kept] or ["{}"] * len(chosen)),
        sidecar=np.asarray("".join(r.to_json() + "\n" for r in kept)),
        meta=np.asarray(
            json.dumps(
                {
                    "format": NPZ_FORMAT,
                    "fps": int(info["fps"]),
                    "task": dataset_task(root, records),
                    "profile": dataset_profile(root).to_dict(),
                    "features": {k: {**v, "shape": list(v["shape"])} for k, v in features.items()},
                    "dataset_info": dataset_info_for(root),
                    "source": str(root),
                    "split": split,
                }
            )
        ),
    )
    for i in chosen:  # the simulated rig's ground truth follows its episode (import puts it back)
        for name, arr in sidecar.load_ground_truth(root, i).items():
            payload[f"{GROUND_TRUTH_PREFIX}{i}.{name}"] = arr
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_name(f".{output.name}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, allow_pickle=False, **payload)
    tmp.replace(output)
    return ExportSummary(
        output,
        len(chosen),
        int(mask.shape[1]),
        int(lengths.sum()),
        {k: tuple(v.shape) for k, v in payload.items() if v.ndim and not k.startswith(GROUND_TRUTH_PREFIX)},
    )


def load_npz(path: str | Path) -> dict[str, NDArray[Any]]:
    """An exported .npz, read without pickle."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise DatasetEditError(f"{path} is not a readable .npz without pickle ({e})") from None
    if "meta" not in data or json.loads(str(data["meta"])).get("format") != NPZ_FORMAT:
        raise DatasetEditError(f"{path} was not written by `tasa-dataset export` (no {NPZ_FORMAT} meta)")
    return data


def npz_episodes(data: dict[str, NDArray[Any]]) -> Iterator[tuple[EpisodeFrames, sidecar.EpisodeRecord]]:
    """The episodes of an exported .npz, unpadded, with their sidecar records."""
    meta = json.loads(str(data["meta"]))
    records = sidecar.parse_episodes(str(data["sidecar"]), source="npz sidecar")
    by_index = {r.episode_index: r for r in records}
    ground_truth: dict[int, dict[str, NDArray[Any]]] = {}
    for key, arr in data.items():
        if key.startswith(GROUND_TRUTH_PREFIX):
            index, _, name = key[len(GROUND_TRUTH_PREFIX) :].partition(".")
            if index.isdigit() and name:
                ground_truth.setdefault(int(index), {})[name] = arr
    for i, (ep, length) in enumerate(zip(data["episode_index"], data["lengths"])):
        arrays = {k: np.ascontiguousarray(data[k][i, : int(length)]) for k in meta["features"]}
        frames = EpisodeFrames(int(ep), str(data["task"][i]), arrays, ground_truth.get(int(ep), {}))
        record = by_index.get(int(ep)) or sidecar.EpisodeRecord(
            episode_index=int(ep), task=meta.get("task") or "unknown", rig="import"
        )
        yield frames, record


def npz_features(data: dict[str, NDArray[Any]]) -> tuple[int, dict[str, dict[str, Any]], HandProfile, dict[str, Any]]:
    """fps, features, hand profile and dataset.json contents stored in an exported .npz."""
    meta = json.loads(str(data["meta"]))
    features = {k: {**v, "shape": tuple(v["shape"])} for k, v in meta["features"].items()}
    return int(meta["fps"]), features, HandProfile.from_dict(meta["profile"]), dict(meta.get("dataset_info") or {})


def import_npz(
    source: str | Path, output_root: str | Path, dry_run: bool = False, report: Callable[[str], None] = print
) -> Verification:
    """A new dataset at `output_root` from an exported .npz (frames, sidecar and dataset metadata)."""
    from tasa_data.datasets.atomic import create_dataset

    source, output_root = Path(source), Path(output_root)
    data = load_npz(source)
    fps, features, profile, info = npz_features(data)
    meta_task = json.loads(str(data["meta"])).get("task")
    if features != profile.feature_spec():
        raise DatasetEditError(f"{source}: its features are not the dataset contract of its hand profile")
    lengths = data["lengths"]
    report(
        f"import {len(lengths)} episodes ({int(lengths.sum())} frames at {fps} fps) from {source} -> {output_root}"
        + (" (dry run: nothing written)" if dry_run else "")
    )
    expect = Verification(episodes=len(lengths), frames=int(lengths.sum()), records=len(lengths))
    if dry_run:
        return expect
    if output_root.exists():
        raise DatasetEditError(f"{output_root} already exists: choose a new --output_root (nothing was written)")
    info = {**info, "profile": profile.to_dict(), "fps": fps}
    create_dataset(
        output_root,
        "import",
        lambda staging: write_dataset(staging, meta_task, fps, profile, npz_episodes(data), info),
        {"source": str(source.resolve()), "format": "npz"},
    )
    report(f"wrote {output_root}: {len(lengths)} episodes, {int(lengths.sum())} frames")
    return expect
