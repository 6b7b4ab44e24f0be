"""The quality gate: an episode whose samples were too often stale, or too old, is never saved silently.

After each episode the recorder compares, per stream, the share of ticks whose sample was stale and the
sample age p99 at the tick with bounds (`QualityBounds`: 5 % stale and 3 stream periods by default). A stream
over either bound makes the episode *degraded*: it is faulted with the figures (which stream, its share, its
p99, the bound), or, with `--keep_degraded true`, saved and marked (`sync.quality.degraded` and
`extra.degraded` in its sidecar record). The figures are in every episode's `sync.quality`, degraded or not.

A stream's period is the rate its device delivers at by design, from the rig config: the Allegro PD period for
`follower`, the leader's `read_hz` for `leader` and `action` (teleop forwards each leader sample as the new
target), XELA's 100 Hz for `tactile`, the camera's fps for `camera_<name>`; `--quality.periods_ms.<stream>`
overrides one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

# XELA's servers stream at 100 Hz (the uSkin default); the fake serves the same rate.
XELA_RATE_HZ = 100.0
# The leader's period when it reads as fast as it can (read_hz 0): 200 Hz, the driver's default read rate.
LEADER_FALLBACK_HZ = 200.0


@dataclass
class StreamPeriods:
    """Each stream's period (ms) for the age bound; unset (None): the period from the rig config."""

    follower: float | None = None
    action: float | None = None
    tactile: float | None = None
    leader: float | None = None
    # Every camera stream (camera_<name>).
    camera: float | None = None

    def get(self, stream: str) -> float | None:
        return self.camera if stream.startswith("camera") else getattr(self, stream, None)


@dataclass
class QualityBounds:
    """When a finished episode counts as degraded (`--quality.<field>`)."""

    # A stream whose samples were stale at more than this share of the ticks (in percent) degrades the episode.
    max_stale_pct: float = 5.0
    # A stream whose sample age p99 at the tick is over this many of its periods degrades the episode.
    max_age_periods: float = 3.0
    # Per-stream period overrides (ms); see the module docstring for where the defaults come from.
    periods_ms: StreamPeriods = field(default_factory=StreamPeriods)

    def validate(self) -> QualityBounds:
        if not (self.max_stale_pct >= 0 and not math.isnan(self.max_stale_pct)):
            raise ValueError(f"quality.max_stale_pct must be >= 0, got {self.max_stale_pct}")
        if not self.max_age_periods > 0:
            raise ValueError(f"quality.max_age_periods must be positive, got {self.max_age_periods}")
        for name in ("follower", "action", "tactile", "leader", "camera"):
            v = getattr(self.periods_ms, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"quality.periods_ms.{name} must be a positive number of ms, got {v}")
        return self


def rig_periods_ms(devices: Any) -> dict[str, float]:
    """Each stream's design period (ms) from a `RigConfig` (see the module docstring)."""
    out: dict[str, float] = {}
    allegro = getattr(getattr(devices, "allegro", None), "config", None)
    period = getattr(allegro, "period_ms", None)
    if isinstance(period, int | float) and period > 0:
        out["follower"] = float(period)
    leader = getattr(getattr(devices, "leader", None), "config", None)
    read_hz = getattr(leader, "read_hz", None)
    hz = float(read_hz) if isinstance(read_hz, int | float) and read_hz > 0 else LEADER_FALLBACK_HZ
    out["leader"] = out["action"] = 1e3 / hz
    out["tactile"] = 1e3 / XELA_RATE_HZ
    camera = getattr(devices, "camera", None)
    if camera is not None:
        cfg = camera.config
        if getattr(cfg, "fps", 0):
            out[f"camera_{cfg.name}"] = 1e3 / float(cfg.fps)
    return out


# Steal time over an episode from which the gate names the hypervisor (one stall of 25 ms on both of 2 vCPUs).
STEAL_NOTABLE_MS = 50.0


def judge_quality(summary: Mapping[str, Any], periods_ms: Mapping[str, float], bounds: QualityBounds) -> dict[str, Any]:
    """The gate's verdict on one episode's `SyncStats.summary()`: JSON-safe, with the figures per stream.

    {"degraded": bool, "problems": [one line per stream over a bound], "host_stall": bool, "host_steal_ms",
     "max_stale_pct", "max_age_periods", "streams": {name: {"stale_pct", "age_ms_p99", "period_ms", "age_bound_ms"}}}

    host_steal_ms: the summary's (the session adds the steal time over the episode where the kernel reports it).
    """
    ticks = int(summary.get("ticks", 0))
    stale = summary.get("stale") or {}
    ages = summary.get("age_ms") or {}
    streams: dict[str, dict[str, Any]] = {}
    problems: list[str] = []
    over_names: set[str] = set()
    for name in sorted(set(stale) | set(ages)):
        override = bounds.periods_ms.get(name)
        period = override if override is not None else periods_ms.get(name)
        share = 100.0 * int(stale.get(name, 0)) / ticks if ticks else 0.0
        p99 = float((ages.get(name) or {}).get("p99", 0.0))
        bound = None if period is None else bounds.max_age_periods * float(period)
        streams[name] = {
            "stale_pct": round(share, 2),
            "age_ms_p99": round(p99, 3),
            "period_ms": None if period is None else round(float(period), 3),
            "age_bound_ms": None if bound is None else round(bound, 3),
        }
        if not ticks:
            continue
        over = []
        if share > bounds.max_stale_pct:
            over.append(f"{share:.1f} % of samples stale (bound {bounds.max_stale_pct:g} %)")
        if bound is not None and p99 > bound:
            over.append(
                f"sample age p99 {p99:.1f} ms (bound {bound:.1f} ms: {bounds.max_age_periods:g} x its "
                f"{float(period or 0):.1f} ms period)"
            )
        if over:
            problems.append(f"{name} " + ", ".join(over))
            over_names.add(name)
    return {
        "degraded": bool(problems),
        "problems": problems,
        "host_stall": _host_stall(summary, streams, over_names),
        "host_steal_ms": summary.get("host_steal_ms"),
        "max_stale_pct": bounds.max_stale_pct,
        "max_age_periods": bounds.max_age_periods,
        "streams": streams,
    }


def _host_stall(summary: Mapping[str, Any], streams: Mapping[str, Any], over: set[str]) -> bool:
    """Every timed stream over a bound, with late ticks: the host held back all the real-time processes together
    (the tick, the PD loop and every reader run apart), which no single device does."""
    timed = {name for name, s in streams.items() if s["period_ms"] is not None}
    return bool(timed) and int(summary.get("late_ticks", 0)) > 0 and timed <= over


def describe(quality: Mapping[str, Any]) -> str:
    """One line for the person: which streams were over which bound, and what the host did meanwhile (every stream
    over at once with late ticks: the host stalled; steal time over the episode: the hypervisor)."""
    line = "degraded samples: " + "; ".join(quality.get("problems") or ["none"])
    steal = quality.get("host_steal_ms") or 0.0
    hypervisor = (
        f"the hypervisor kept this VM's CPUs off for {steal:.0f} ms during the episode (steal time), when no process "
        "in it runs, whatever its priority"
        if steal >= STEAL_NOTABLE_MS
        else None
    )
    see = "see docs/recording.md, 'When the host stalls'"
    if quality.get("host_stall"):
        why = hypervisor or "the host held back the recorder's real-time processes (a saturated CPU)"
        return line + f". Every stream at once, with late ticks: {why}; {see}; not a device"
    if hypervisor and quality.get("problems"):
        return line + f". Meanwhile {hypervisor}; {see}"
    return line
