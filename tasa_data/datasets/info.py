"""Dataset summary: episodes per task, condition and split, durations, outcomes and synchronization figures.

Read from meta/info.json and the sidecar only (no frames), so it is instant on any dataset size.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tasa_data.datasets import sidecar


@dataclass
class _SyncTotals:
    """Synchronization figures summed over the episodes (the worst p99 lateness)."""

    ticks: int = 0
    late_ticks: int = 0
    missed_ticks: int = 0
    stale: defaultdict[str, int] = field(default_factory=lambda: defaultdict(int))
    lateness_ms_p99_max: float = 0.0

    def add(self, s: dict[str, Any]) -> None:
        self.ticks += int(s.get("ticks", 0))
        self.late_ticks += int(s.get("late_ticks", 0))
        self.missed_ticks += int(s.get("missed_ticks", 0))
        for k, v in (s.get("stale") or {}).items():
            self.stale[k] += int(v)
        self.lateness_ms_p99_max = max(self.lateness_ms_p99_max, float(s.get("lateness_ms_p99", 0.0)))

    def to_dict(self) -> dict[str, Any]:
        return {
            "ticks": self.ticks,
            "late_ticks": self.late_ticks,
            "missed_ticks": self.missed_ticks,
            "stale": dict(self.stale),
            "lateness_ms_p99_max": self.lateness_ms_p99_max,
        }


def dataset_info(root: str | Path) -> dict[str, Any]:
    """A JSON-safe summary of a toolkit dataset."""
    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        raise FileNotFoundError(f"{root}: no meta/info.json: not a LeRobot dataset (check the path)")
    info = json.loads(info_path.read_text(encoding="utf-8"))
    fps = float(info.get("fps") or 0) or 1.0
    records = sidecar.read_episodes(root)
    dinfo = sidecar.read_dataset_info(root)
    groups: dict[tuple[str, str, str], dict[str, Any]] = defaultdict(
        lambda: {"episodes": 0, "frames": 0, "outcomes": defaultdict(int)}
    )
    sync = _SyncTotals()
    rigs: dict[str, int] = defaultdict(int)
    faulted = degraded = 0
    ages: list[dict[str, Any]] = []
    for r in records:
        label = " ".join(f"{k}={v}" for k, v in r.condition.items()) or "none"
        g = groups[(r.task, label, r.split)]
        g["episodes"] += 1
        g["frames"] += r.length
        g["outcomes"][r.outcome] += 1
        rigs[r.rig] += 1
        faulted += "fault" in r.extra
        degraded += "degraded" in r.extra
        sync.add(r.sync or {})
        ages.append(_episode_ages(r))
    cameras = []
    for key, ft in (info.get("features") or {}).items():
        if isinstance(ft, dict) and ft.get("dtype") == "video":
            vinfo = ft.get("info") or {}
            shape = list(ft.get("shape") or [0, 0, 0])
            cameras.append(
                {
                    "key": key,
                    "height": shape[0],
                    "width": shape[1],
                    "codec": vinfo.get("video.codec"),
                    "fps": vinfo.get("video.fps"),
                }
            )
    return {
        "root": str(root),
        "task": dinfo.get("task"),
        "cameras": cameras,
        "fps": info.get("fps"),
        "episodes": info.get("total_episodes", 0),
        "frames": info.get("total_frames", 0),
        "duration_s": round(info.get("total_frames", 0) / fps, 3),
        "sidecar_records": len(records),
        "rigs": dict(rigs),
        "faulted_kept": faulted,
        "degraded_kept": degraded,
        "episode_ages": ages,
        "groups": [
            {
                "task": task,
                "condition": label,
                "split": split,
                "episodes": g["episodes"],
                "duration_s": round(g["frames"] / fps, 3),
                "mean_episode_s": round(g["frames"] / fps / g["episodes"], 3),
                "outcomes": dict(g["outcomes"]),
            }
            for (task, label, split), g in sorted(groups.items())
        ],
        "sync": sync.to_dict(),
        "coverage": coverage_text(root),
    }


def _episode_ages(r: sidecar.EpisodeRecord) -> dict[str, Any]:
    """One episode's sample age p99 and stale share per stream (from its sync figures), and the quality verdict."""
    s = r.sync or {}
    ticks = int(s.get("ticks", 0)) or 1
    return {
        "episode": r.episode_index,
        "age_ms_p99": {k: float((v or {}).get("p99", 0.0)) for k, v in (s.get("age_ms") or {}).items()},
        "stale_pct": {k: round(100.0 * int(v) / ticks, 1) for k, v in (s.get("stale") or {}).items()},
        "degraded": bool((s.get("quality") or {}).get("degraded")) or "degraded" in r.extra,
    }


def coverage_text(root: Path) -> str:
    """Which conditions still lack episodes for the paper's protocol, per split ("" if unknown task)."""
    from tasa_data.datasets.coverage import coverage_for_root

    try:
        return coverage_for_root(root).format(only_lacking=True)
    except (ValueError, KeyError):
        return ""


def format_info(d: dict[str, Any]) -> str:
    """The summary as a short table for the terminal."""
    lines = [
        f"{d['root']}: task {d['task']}, {d['episodes']} episodes, {d['frames']} frames "
        f"({d['duration_s']:.1f} s at {d['fps']} Hz), rigs {d['rigs'] or '-'}",
        f"  {'task':<11} {'condition':<26} {'split':<6} {'episodes':>8} {'total s':>9} {'mean s':>7}  outcomes",
    ]
    for g in d["groups"]:
        outcomes = ", ".join(f"{k} {v}" for k, v in sorted(g["outcomes"].items()))
        lines.append(
            f"  {g['task']:<11} {g['condition']:<26} {g['split']:<6} {g['episodes']:>8} "
            f"{g['duration_s']:>9.1f} {g['mean_episode_s']:>7.1f}  {outcomes}"
        )
    for c in d.get("cameras") or []:
        lines.append(
            f"  camera: {c['key']} {c['width']}x{c['height']} video ({c['codec'] or 'not encoded yet'}, "
            f"{c['fps'] or '-'} fps), one mp4 per episode"
        )
    if not d.get("cameras"):
        lines.append("  cameras: none")
    s = d["sync"]
    stale = ", ".join(f"{k} {v}" for k, v in s["stale"].items() if v) or "none"
    lines.append(
        f"  sync: {s['ticks']} ticks, {s['late_ticks']} late, {s['missed_ticks']} missed, "
        f"worst episode p99 lateness {s['lateness_ms_p99_max']:.2f} ms, stale samples: {stale}"
    )
    ages = [e for e in d.get("episode_ages") or [] if e["age_ms_p99"]]  # generated episodes have none
    streams = sorted({k for e in ages for k in e["age_ms_p99"]})
    if streams:
        lines.append("  sample age p99 per recorded episode (ms; stale share in brackets):")
        for e in ages:
            cells = " ".join(
                f"{k} {e['age_ms_p99'].get(k, 0.0):.1f} ({e['stale_pct'].get(k, 0.0):g} %)" for k in streams
            )
            lines.append(f"    episode {e['episode']:>4}: {cells}{'  DEGRADED' if e['degraded'] else ''}")
    if d["sidecar_records"] != d["episodes"]:
        lines.append(
            f"  warning: {d['sidecar_records']} sidecar records for {d['episodes']} episodes: run tasa-dataset check"
        )
    if d["faulted_kept"]:
        lines.append(f"  {d['faulted_kept']} faulted episodes kept (extra.fault in the sidecar)")
    if d.get("degraded_kept"):
        lines.append(f"  {d['degraded_kept']} degraded episodes kept (extra.degraded, sync.quality in the sidecar)")
    if d.get("coverage"):
        lines.append("  coverage against the paper's protocol:")
        lines.extend("    " + line for line in d["coverage"].splitlines())
    return "\n".join(lines)
