"""Dataset validation: a toolkit dataset loads with stock lerobot and agrees with its contract and sidecar.

`check_dataset(root)` loads the dataset with stock `LeRobotDataset(repo_id, root=...)`, then checks the
features against the hand profile's contract, the fps, one sidecar record per episode with the right
length and a catalogue condition (a split other than the catalogue's is a warning: the recorded split is
the truth), monotonic tick times, each camera's video (the mp4 exists, holds one frame per episode frame on
the fps grid, and decodes). Before loading it looks at the files as stock lerobot reads them
(`stock_view.crash_state_problems`): a crash state in which stock lerobot would load wrong frames or a wrong
count, or refuse, fails; a waiting crash journal or a staged leftover that stock lerobot does not read is a
warning. Each problem is one line naming what to check.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from tasa_data.datasets import journal, sidecar
from tasa_data.datasets.stock_view import crash_state_problems
from tasa_data.datasets.tasks import UnknownConditionError, get_task
from tasa_data.hand import DEFAULT_PROFILE, TIMING_STREAMS, HandProfile, timing_key

if TYPE_CHECKING:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset


@dataclass
class CheckReport:
    root: str
    episodes: int = 0
    frames: int = 0
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        return {
            "root": self.root,
            "ok": self.ok,
            "episodes": self.episodes,
            "frames": self.frames,
            "problems": self.problems,
            "warnings": self.warnings,
        }


def _episode_columns(root: Path, columns: list[str]) -> dict[str, NDArray[Any]]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted(p for p in (root / "data").glob("*/*.parquet") if not p.name.startswith("."))
    table = pa.concat_tables([pq.read_table(f, columns=columns) for f in files]) if files else None
    if table is None:
        return {c: np.zeros(0) for c in columns}
    return {c: np.asarray(table.column(c).to_numpy(zero_copy_only=False)) for c in columns}


def check_dataset(root: str | Path, repo_id: str | None = None) -> CheckReport:
    """Validate a dataset; the report's problems are empty when it is good."""
    root = Path(root)
    report = CheckReport(str(root))
    if not (root / "meta" / "info.json").exists():
        report.problems.append(f"{root}: no meta/info.json: not a LeRobot dataset (check the path)")
        return report
    # Crash states first, from the files as stock lerobot reads them: a state it misreads fails here, before the
    # load below could read wrong frames (or look for the dataset on the Hub).
    crash_problems, crash_warnings = crash_state_problems(root)
    report.problems += crash_problems
    report.warnings += crash_warnings
    if crash_problems:
        return report
    if no_episodes(root):
        report.problems.append(NO_EPISODES.format(root=root))
        return report
    journal_dir = root / sidecar.JOURNAL_DIR
    pending = sorted(journal_dir.glob("episode_*.npz")) if journal_dir.is_dir() else []
    journaled = {int(p.stem.split("_")[-1]) for p in pending if p.stem.split("_")[-1].isdigit()}
    journaled |= {i for first, count, _ in journal.pending_groups(root) for i in range(first, first + count)}
    if pending:  # the committed episodes load correctly; the journaled one is not in the dataset yet
        report.warnings.append(
            f"{len(pending)} journaled episode(s) not yet completed in the dataset (a recorder was killed, or is "
            f"saving): run `tasa-dataset repair --root {root}`"
        )
    for missing in _missing_videos(root):
        report.problems.append(f"{missing} is missing (a committed episode refers to it): check the videos/ folder")
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        ds = LeRobotDataset(repo_id or f"local/{root.name}", root=root, video_backend="pyav")
        report.episodes, report.frames = ds.num_episodes, ds.num_frames
        fps = ds.fps
        features = ds.features
        # Rows beyond info.json's count (an interrupted save) are not part of the dataset stock lerobot loads.
        episode_rows = [e for e in ds.meta.episodes if int(e["episode_index"]) < ds.num_episodes]
        ep_lengths = {int(e["episode_index"]): int(e["length"]) for e in episode_rows}
        ep_rows = {int(e["episode_index"]): e for e in episode_rows}
    except Exception as e:
        report.problems.append(
            f"stock LeRobotDataset does not load {root}: {type(e).__name__}: {str(e)[:300]}; "
            f"try `tasa-dataset repair --root {root}`"
        )
        return report

    try:
        dinfo = sidecar.read_dataset_info(root)
    except sidecar.SidecarError as e:
        report.problems.append(str(e))
        dinfo = {}
    profile: HandProfile = DEFAULT_PROFILE
    if "profile" in dinfo:
        try:
            profile = HandProfile.from_dict(dinfo["profile"])
        except (TypeError, ValueError) as e:
            report.problems.append(f"meta/tasa/dataset.json: bad hand profile ({e})")
    else:
        report.warnings.append("no meta/tasa/dataset.json: checked against the default hand profile")
    if "fps" in dinfo and dinfo["fps"] != fps:
        report.problems.append(f"fps {fps} in meta/info.json but {dinfo['fps']} in meta/tasa/dataset.json")
    for key, ft in profile.feature_spec().items():
        have = features.get(key)
        if have is None:
            report.problems.append(f"feature {key} of the contract is missing")
            continue
        if have["dtype"] != ft["dtype"] or tuple(have["shape"]) != tuple(ft["shape"]):
            report.problems.append(
                f"feature {key} is {have['dtype']} {tuple(have['shape'])}, contract {ft['dtype']} {tuple(ft['shape'])}"
            )
        elif ft["names"] is not None and list(have.get("names") or []) != list(ft["names"]):
            report.problems.append(f"feature {key} names differ from the hand profile's")

    _check_videos(root, ds, features, ep_rows, dinfo, report)

    try:
        records = sidecar.read_episodes(root)
    except sidecar.SidecarError as e:
        report.problems.append(f"sidecar: {e}; try `tasa-dataset repair --root {root}`")
        records = []
    by_index = {r.episode_index: r for r in records}
    unrecorded = sorted(set(ep_lengths) - set(by_index))
    completing = [i for i in unrecorded if i in journaled]  # committed, its record still in the journal
    if completing:
        report.warnings.append(f"episodes {completing[:10]} have their sidecar record in the journal still")
        unrecorded = [i for i in unrecorded if i not in journaled]
    extra = sorted(set(by_index) - set(ep_lengths))
    if unrecorded and not sidecar.episodes_path(root).exists():
        report.problems.append(
            f"no sidecar (meta/tasa/episodes.jsonl; stock lerobot edits remove meta/tasa): "
            f"run `tasa-dataset adopt --root {root}` (add --from_sidecar=<the original dataset> if you have it)"
        )
    elif unrecorded:
        report.problems.append(f"episodes {unrecorded[:10]} have no sidecar record")
    if extra:
        report.problems.append(f"sidecar records for episodes {extra[:10]} that the dataset does not have")
    task_name = dinfo.get("task")
    off_catalogue: list[int] = []  # conditioned tasks: a split other than the catalogue's (relabelled)
    adopted: list[int] = []  # records rebuilt by `adopt` with labels it could not recover
    for idx, rec in sorted(by_index.items()):
        if idx not in ep_lengths:
            continue
        where = f"episode {idx}"
        if rec.length != ep_lengths[idx]:
            report.problems.append(f"{where}: sidecar length {rec.length}, dataset {ep_lengths[idx]} frames")
        if task_name is not None and rec.task != task_name:
            report.problems.append(f"{where}: task {rec.task!r} in a dataset of {task_name!r}")
        # The recorded split is the truth (relabel and every edit keep it); the catalogue's split of the
        # condition is only compared. Self-touch splits by recording order, which edits renumber: no comparison.
        try:
            task = get_task(rec.task)
            if task.axes and rec.split != task.split(rec.condition, idx):
                off_catalogue.append(idx)
            else:
                task.validate(rec.condition)
        except UnknownConditionError as e:
            report.problems.append(f"{where}: {e}")
        if (rec.extra.get("adopted") or {}).get("unrecovered"):
            adopted.append(idx)
        if rec.baseline is not None and len(rec.baseline) != profile.n_tactile:
            report.problems.append(f"{where}: baseline has {len(rec.baseline)} values, expected {profile.n_tactile}")

    if off_catalogue:
        report.warnings.append(
            f"episodes {_some(off_catalogue)} have a split other than the catalogue's for their condition "
            "(kept as recorded, e.g. after `relabel --set_split`)"
        )
    if adopted:
        report.warnings.append(
            f"episodes {_some(adopted)} were adopted without all their labels (see extra.adopted.unrecovered in "
            "meta/tasa/episodes.jsonl): relabel them with `tasa-dataset relabel`"
        )

    tick_key = timing_key("tick")
    if tick_key in features:
        cols = _episode_columns(root, ["episode_index", tick_key])
        ep, tick = cols["episode_index"], cols[tick_key].reshape(-1)
        for idx in np.unique(ep):
            t = tick[ep == idx]
            if t.size > 1 and not np.all(np.diff(t) > 0):
                report.problems.append(f"episode {int(idx)}: tick times are not increasing")
        stamps = [timing_key(s) for s in TIMING_STREAMS[1:] if timing_key(s) in features]
        if stamps:
            cols = _episode_columns(root, stamps)
            for k in stamps:
                if np.any(cols[k] <= 0):
                    report.warnings.append(f"{k}: some frames have no sample time")
    return report


NO_EPISODES = (
    "{root} has no episodes (nothing recorded into it yet, or every episode deleted): "
    "record into it with `tasa-record --root {root}`, or remove the folder"
)


def no_episodes(root: Path) -> bool:
    """A dataset with no episodes at all: info.json says 0, and no data, episodes metadata or journal is left
    (a crash state with committed files is not empty: check reports it and repair restores it)."""
    try:
        total = int(json.loads((root / "meta" / "info.json").read_text(encoding="utf-8")).get("total_episodes", -1))
    except (OSError, ValueError, TypeError, AttributeError):
        return False
    if total != 0:
        return False
    for folder in (root / "data", root / "meta" / "episodes", root / sidecar.JOURNAL_DIR):
        if folder.is_dir() and any(p.is_file() for p in folder.rglob("*")):
            return False
    return True


def _some(indices: list[int], limit: int = 10) -> str:
    """Episode indices for a one-line message: the first `limit`, then how many more."""
    shown = ", ".join(map(str, indices[:limit]))
    return f"[{shown}]" if len(indices) <= limit else f"[{shown}, ... {len(indices) - limit} more]"


def _missing_videos(root: Path) -> list[str]:
    """Video files the episodes metadata refers to that are not there (stock lerobot fails to open those)."""
    import pyarrow.parquet as pq

    try:
        info = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8"))
        template = info.get("video_path")
        keys = [k for k, ft in info.get("features", {}).items() if ft.get("dtype") == "video"]
    except (OSError, ValueError, AttributeError):
        return []
    if not keys or not template:
        return []
    missing = []
    for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        if path.name.startswith("."):
            continue
        try:
            rows = pq.read_table(path).to_pylist()
        except Exception:
            continue  # the lerobot load below reports an unreadable file
        for row in rows:
            for key in keys:
                chunk, file = row.get(f"videos/{key}/chunk_index"), row.get(f"videos/{key}/file_index")
                if chunk is None or file is None:
                    continue
                rel = template.format(video_key=key, chunk_index=int(chunk), file_index=int(file))
                if not (root / rel).is_file():
                    missing.append(f"episode {row.get('episode_index')}: video {rel}")
    return missing


def _video_frame_times(path: Path) -> list[float]:
    """Presentation times (s) of every frame in an mp4, read from its packets (no decoding)."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        time_base = stream.time_base
        if time_base is None:
            raise ValueError("its video stream has no time base")
        times = [float(p.pts * time_base) for p in container.demux(stream) if p.pts is not None]
    return sorted(times)


def _check_videos(
    root: Path,
    ds: LeRobotDataset,
    features: dict[str, dict[str, Any]],
    ep_rows: dict[int, dict[str, Any]],
    dinfo: dict[str, Any],
    report: CheckReport,
) -> None:
    """Each video feature: lerobot's shape and names, and per episode an mp4 with one frame per episode frame."""
    video_keys = [k for k, ft in features.items() if ft.get("dtype") == "video"]
    try:
        cameras = {c.feature_key for c in sidecar.cameras_of(dinfo)}
    except sidecar.SidecarError as e:
        report.problems.append(f"meta/tasa/dataset.json cameras: {e}")
        cameras = set(video_keys)
    for key in sorted(set(video_keys) - cameras):
        report.warnings.append(f"video {key} has no camera entry in meta/tasa/dataset.json (not recorded here)")
    for key in sorted(cameras - set(video_keys)):
        report.problems.append(f"meta/tasa/dataset.json names camera video {key}, meta/info.json has no such feature")
    fps, tol = float(ds.fps), float(getattr(ds, "tolerance_s", 1e-4))
    for key in video_keys:
        ft = features[key]
        shape = tuple(ft.get("shape") or ())
        if len(shape) != 3 or shape[2] != 3 or list(ft.get("names") or []) != sidecar.VIDEO_NAMES:
            report.problems.append(
                f"video {key}: shape {shape} names {ft.get('names')}, lerobot's layout is (height, width, 3) "
                f"named {sidecar.VIDEO_NAMES}"
            )
        for idx, row in sorted(ep_rows.items()):
            where = f"episode {idx}: video {key}"
            try:
                chunk, file = int(row[f"videos/{key}/chunk_index"]), int(row[f"videos/{key}/file_index"])
                t_from = float(row[f"videos/{key}/from_timestamp"])
            except (KeyError, TypeError, ValueError):
                report.problems.append(f"{where}: no video columns in meta/episodes; try `tasa-dataset repair`")
                continue
            path = root / ds.meta.video_path.format(video_key=key, chunk_index=chunk, file_index=file)
            if not path.is_file():
                report.problems.append(f"{where}: {path.relative_to(root)} is missing; try `tasa-dataset repair`")
                continue
            try:
                times = _video_frame_times(path)
            except Exception as e:
                report.problems.append(f"{where}: {path.relative_to(root)} does not open ({type(e).__name__}: {e})")
                continue
            length = int(row["length"])
            # lerobot looks each frame up at from_timestamp + frame_index / fps, within its tolerance.
            wanted = [t_from + i / fps for i in range(length)]
            got = [t for t in times if t_from - tol <= t <= t_from + (length - 1) / fps + tol]
            if len(got) != length or any(abs(a - b) > tol for a, b in zip(got, wanted, strict=False)):
                report.problems.append(
                    f"{where}: {len(got)} frames on the {fps:g} Hz grid in {path.relative_to(root)}, the episode has "
                    f"{length}: the video does not match its episode"
                )
    if video_keys and ep_rows:
        try:  # one frame through stock lerobot's decoder
            first = int(ep_rows[min(ep_rows)]["dataset_from_index"])
            ds[first]
        except Exception as e:
            report.problems.append(
                f"video frames do not decode through LeRobotDataset ({type(e).__name__}: {str(e)[:200]})"
            )


def format_report(report: CheckReport) -> str:
    lines = [f"{report.root}: {report.episodes} episodes, {report.frames} frames: " + ("OK" if report.ok else "FAIL")]
    lines += [f"  problem: {p}" for p in report.problems]
    lines += [f"  warning: {w}" for w in report.warnings]
    from tasa_data.datasets.info import coverage_text

    cov = coverage_text(Path(report.root))
    if cov:
        lines.append("  coverage against the paper's protocol (not a failure):")
        lines.extend("    " + line for line in cov.splitlines())
    return "\n".join(lines)


def report_json(report: CheckReport) -> str:
    return json.dumps(report.to_dict(), indent=2)
