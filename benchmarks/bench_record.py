"""Recording benchmark: the 10 Hz synchronizer on the simulated rig and on the wire fakes while episodes are saved.

Records back-to-back episodes through the real session, writer thread included: four minutes on the
simulated rig (the simulated world and the three fakes run inside the recorder's process), then two
minutes on the `fake` rig (the wire-level fakes without the world: closer to a real rig, whose devices are
not in the process), then two minutes on the `fake` rig while a thread of the recorder holds the GIL for
tens of ms five times a second (`GilHog`). Episodes alternate where the 10 Hz clock runs: in the tick
process (the default, with its 2 ms spin before each deadline and with a 10 ms one) and on a thread of the
recorder, so they are compared in the same minutes. During each pass a bare 10 Hz deadline loop at the
tick's priority runs in an otherwise idle process (the "host floor": on a shared VM the host pauses the
guest for milliseconds, and no process can be more punctual than that). Then lerobot-record's pacing (sleep
what is left of the period after each iteration, stop on elapsed time) runs on the same streams for
comparison. Prints tick lateness p50/p99/max, sample ages per stream, frames per episode against
fps x duration, commit time per episode, and CPU use. --quick: 30 s passes.
"""

from __future__ import annotations

import contextlib
import os
import resource
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from _common import HostFloor, parse_args, report

FPS = 10
# Where the 10 Hz clock runs and how long it spins before each deadline, alternated episode by episode.
MODES = {"process": ("process", 0.002), "process, 10 ms spin": ("process", 0.010), "thread": ("thread", 0.002)}


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class GilHog:
    """A thread of the recorder that holds the GIL for tens of ms at a time, five times a second: what a plot,
    a big JSON or Arrow conversion, or a user's callback does to every other thread of the process. Sorting a
    list of floats runs in C without ever giving the GIL up."""

    def __init__(self, n: int = 300_000, every_s: float = 0.2) -> None:
        import random

        self.data = [random.random() for _ in range(n)]
        self.every_s = every_s
        self.stop = threading.Event()
        self.held_ms: list[float] = []
        self._thread = threading.Thread(target=self._run, name="gil-hog", daemon=True)

    def _run(self) -> None:
        while not self.stop.wait(self.every_s):
            t = time.perf_counter()
            sorted(self.data)
            self.held_ms.append((time.perf_counter() - t) * 1e3)

    def __enter__(self) -> GilHog:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self._thread.join()


def _record_pass(backend: str, total_s: float, episode_s: float, compare_s: float = 0.0, hog: bool = False) -> dict:
    """Record total_s of back-to-back episodes on `backend`; with compare_s, then the relative-sleep loop; with
    hog, while a `GilHog` runs."""
    from tasa_data.datasets.tasks import get_task
    from tasa_data.datasets.writer import AsyncEpisodeWriter, DatasetWriter
    from tasa_data.recorders.control import HeadlessControl
    from tasa_data.recorders.episode import EpisodeBuffer
    from tasa_data.recorders.rig import Rig
    from tasa_data.recorders.rig_config import RigConfig
    from tasa_data.recorders.session import RecordingSession, SessionSettings
    from tasa_data.recorders.sync import relative_sleep_run

    frames = int(episode_s * FPS)
    n_episodes = int(total_s // episode_s)
    task = get_task("self_touch")
    lateness, ages, lengths, fifo = [], {}, [], []
    by_mode: dict[str, list[np.ndarray]] = {m: [] for m in MODES}
    ages_by_mode: dict[str, dict[str, list[np.ndarray]]] = {m: {} for m in MODES}
    missed_by_mode = dict.fromkeys(MODES, 0)
    rel = None
    gil_hog = GilHog() if hog else contextlib.nullcontext()
    with tempfile.TemporaryDirectory() as tmp:
        # Open the writer first, as tasa-record does: its imports (torch, datasets) hold the GIL for a while.
        writer = DatasetWriter(Path(tmp) / "bench", task.name, fps=FPS, rig=backend).open()
        rig = Rig(RigConfig().with_backend(backend), task=task.name).connect()
        settings = SessionSettings(episodes=n_episodes, episode_frames=frames, baseline_s=0.5, progress_every_s=1e9)
        control = HeadlessControl(printer=lambda m: None)
        wall0, cpu0 = time.monotonic(), _cpu_s()
        floor = HostFloor(period_s=1.0 / FPS, realtime_priority=settings.realtime_priority)
        with floor, gil_hog, AsyncEpisodeWriter(writer) as aw:
            session = RecordingSession(rig, aw, task, {}, settings, control)
            orig_record = session.record_episode

            def record_episode(attempt, saved):
                session._sync = None
                mode = list(MODES)[attempt % len(MODES)]
                session.settings.tick_isolation, session.settings.tick_spin_s = MODES[mode]
                result = orig_record(attempt, saved)
                if session._sync is None:
                    print(f"attempt {attempt} did not start: {result.reason}", file=sys.stderr)
                    return result
                st = session._sync.stats
                fifo.append(session._sync.priority_applied)
                lateness.append(st.lateness_ns[: st.ticks].copy())
                by_mode[mode].append(st.lateness_ns[: st.ticks].copy())
                missed_by_mode[mode] += st.missed_ticks
                for k, a in st.ages_ns.items():
                    ages.setdefault(k, []).append(a[: st.ticks].copy())
                    ages_by_mode[mode].setdefault(k, []).append(a[: st.ticks].copy())
                if result.status == "saved":
                    lengths.append(result.frames)
                else:
                    print(f"attempt {attempt} {result.status} after {result.frames} frames: {result.reason}")
                return result

            session.record_episode = record_episode
            results = session.run()
            aw.flush()
        wall, cpu = time.monotonic() - wall0, _cpu_s() - cpu0
        if compare_s:
            # lerobot-record's pacing on the same streams, same per-frame work (the buffer append).
            buf = EpisodeBuffer(rig.profile, int(compare_s * FPS) + 10)
            rel = relative_sleep_run(rig.streams(), FPS, compare_s, on_tick=lambda t: buf.append(t))
        rig.disconnect()
    return {
        "backend": backend,
        "asked": n_episodes,
        "frames": frames,
        "results": results,
        "lengths": lengths,
        "late": np.concatenate(lateness) / 1e6 if lateness else np.zeros(1),
        "ages": {k: np.concatenate(v) / 1e6 for k, v in ages.items()},
        "fifo": settings.realtime_priority if fifo and all(fifo) else 0,
        "commits": list(writer.commit_seconds),
        "cpu_pct": 100.0 * cpu / wall,
        "floor": floor.result(),
        "rel": rel,
        "by_mode": {m: np.concatenate(v) / 1e6 if v else np.zeros(0) for m, v in by_mode.items()},
        "missed_by_mode": missed_by_mode,
        "ages_by_mode": {m: {k: np.concatenate(v) / 1e6 for k, v in d.items()} for m, d in ages_by_mode.items()},
        "hog_ms": list(gil_hog.held_ms) if hog else [],
    }


def _pass_figures(p: dict, tag: str) -> list[tuple]:
    late, host, res = p["late"], p["floor"], p["results"]
    lengths, frames = p["lengths"], p["frames"]
    p99 = float(np.percentile(late, 99))
    figures = [
        (f"episodes saved ({tag})", len(lengths), "", f"{p['asked']} asked"),
        (f"faulted attempts ({tag})", sum(r.status == "faulted" for r in res), "", "0"),
        (f"frames per episode min ({tag})", int(min(lengths)) if lengths else 0, "frames", f"= {frames} expected"),
        (f"frames per episode max ({tag})", int(max(lengths)) if lengths else 0, "frames", f"= {frames} expected"),
        (f"tick thread SCHED_FIFO priority ({tag})", p["fifo"], "", "0: normal"),
        (f"tick lateness p50 ({tag})", float(np.percentile(late, 50)), "ms", ""),
        (f"tick lateness p99 ({tag})", p99, "ms", "< 2 ms"),
        (f"tick lateness max ({tag})", float(late.max()), "ms", ""),
        (f"ticks over 2 ms late ({tag})", 100.0 * float((late > 2.0).mean()), "%", "under 1 % for p99 < 2 ms"),
        (f"missed ticks, >= 1 period ({tag})", sum(r.sync.get("missed_ticks", 0) for r in res), "ticks", "0"),
        (f"host floor lateness p99 ({tag})", host["p99_ms"], "ms", "bare 10 Hz loop, same pass"),
        (f"host floor lateness max ({tag})", host["max_ms"], "ms", ""),
        (f"host floor wake-ups over 2 ms late ({tag})", host["late_2ms_pct"], "%", "the VM's own stalls"),
        (f"host floor wake-ups >= 1 period late ({tag})", host["missed_periods"], "ticks", "missed by the bare loop"),
        (f"tick p99 / host floor p99 ({tag})", p99 / max(host["p99_ms"], 1e-9), "x", "same pass"),
    ]
    for mode, a in p["by_mode"].items():
        if not a.size:
            continue
        figures += [
            (f"  tick in a {mode}: p99 ({tag})", float(np.percentile(a, 99)), "ms", f"{a.size} ticks"),
            (f"  tick in a {mode}: over 2 ms late ({tag})", 100.0 * float((a > 2.0).mean()), "%", ""),
            (f"  tick in a {mode}: max ({tag})", float(a.max()), "ms", ""),
            (f"  tick in a {mode}: missed ({tag})", p["missed_by_mode"][mode], "ticks", "0"),
        ]
        for stream, ages in p["ages_by_mode"][mode].items():
            figures.append((f"  tick in a {mode}: {stream} age p99 ({tag})", float(np.percentile(ages, 99)), "ms", ""))
    if p["hog_ms"]:
        h = p["hog_ms"]
        figures.append((f"GIL held by the hog, median ({tag})", float(np.median(h)), "ms", f"{len(h)} times"))
    figures += [
        (f"CPU use while recording ({tag})", p["cpu_pct"], "% of one core", ""),
    ]
    return figures


def main() -> int:
    args = parse_args(__doc__.splitlines()[0])
    from tasa_data.recorders.rig_context import simrig_class

    episode_s = 10.0 if args.quick else 20.0
    passes = []
    if simrig_class() is not None:
        passes.append(("sim", _record_pass("sim", 30.0 if args.quick else 240.0, episode_s)))
    compare_s = 10.0 if args.quick else 30.0
    passes.append(("fake", _record_pass("fake", 30.0 if args.quick else 120.0, episode_s, compare_s=compare_s)))
    passes.append(("fake+hog", _record_pass("fake", 30.0 if args.quick else 120.0, episode_s, hog=True)))
    figures: list[tuple] = []
    for tag, p in passes:
        figures += _pass_figures(p, tag)
    main_tag, main_pass = passes[0]
    for k, a in main_pass["ages"].items():
        figures.append((f"sample age {k} p50 ({main_tag})", float(np.percentile(a, 50)), "ms", ""))
        figures.append((f"sample age {k} p99 ({main_tag})", float(np.percentile(a, 99)), "ms", ""))
    commits = main_pass["commits"]
    rel = next(p["rel"] for _, p in passes if p["rel"] is not None)
    rel_late = rel.lateness_ns[: rel.ticks] / 1e6
    figures += [
        ("episode commit (writer thread) median", float(np.median(commits)) if commits else 0.0, "s", ""),
        ("episode commit max", float(max(commits)) if commits else 0.0, "s", ""),
        (f"relative-sleep loop frames in {compare_s:g} s", int(rel.ticks), "frames", f"{int(compare_s * FPS)} ideal"),
        ("relative-sleep drift from the 10 Hz grid (end)", float(rel_late[-1]) if rel_late.size else 0.0, "ms", ""),
        (
            "absolute-deadline frames / relative-sleep frames (per s)",
            FPS / max(rel.ticks / compare_s, 1e-9),
            "ratio",
            ">= 1",
        ),
    ]
    report("record", figures, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
