"""Recording benchmark: the 10 Hz synchronizer on the simulated rig (or the wire fakes) while episodes are saved.

Records back-to-back episodes for three minutes (20 s with --quick) through the real session, writer
thread included, then runs lerobot-record's pacing (sleep what is left of the period after each iteration,
stop on elapsed time) on the same streams for comparison. Prints tick lateness p50/p99/max, sample ages per
stream, frames per episode against fps x duration, commit time per episode, and CPU use.
"""

from __future__ import annotations

import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from _common import HostFloor, parse_args, report


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main() -> int:
    args = parse_args(__doc__.splitlines()[0])
    from tasa_data.datasets.tasks import get_task
    from tasa_data.datasets.writer import AsyncEpisodeWriter, DatasetWriter
    from tasa_data.recorders.control import HeadlessControl
    from tasa_data.recorders.episode import EpisodeBuffer
    from tasa_data.recorders.rig import Rig, RigConfig, simrig_class
    from tasa_data.recorders.session import RecordingSession, SessionSettings
    from tasa_data.recorders.sync import relative_sleep_run

    backend = "fake" if simrig_class() is None else "sim"
    total_s = 20.0 if args.quick else 180.0
    episode_s = 10.0 if args.quick else 20.0
    fps = 10
    frames = int(episode_s * fps)
    n_episodes = int(total_s // episode_s)
    task = get_task("self_touch")
    lateness, ages, lengths = [], {}, []
    with tempfile.TemporaryDirectory() as tmp:
        # Open the writer first, as tasa-record does: its imports (torch, datasets) hold the GIL for a while.
        writer = DatasetWriter(Path(tmp) / "bench", task.name, fps=fps, rig=backend).open()
        rig = Rig(RigConfig().with_backend(backend), task=task.name).connect()
        settings = SessionSettings(episodes=n_episodes, episode_frames=frames, baseline_s=0.5, progress_every_s=1e9)
        control = HeadlessControl(printer=lambda m: None)
        wall0, cpu0 = time.monotonic(), _cpu_s()
        # A bare 10 Hz deadline loop in an otherwise idle process, at the tick thread's priority: the machine's floor.
        floor = HostFloor(period_s=1.0 / fps, realtime_priority=settings.realtime_priority).__enter__()
        fifo = []
        with AsyncEpisodeWriter(writer) as aw:
            session = RecordingSession(rig, aw, task, {}, settings, control)
            orig_record = session.record_episode

            def record_episode(attempt, saved):
                session._sync = None
                result = orig_record(attempt, saved)
                if session._sync is None:
                    print(f"attempt {attempt} did not start: {result.reason}", file=sys.stderr)
                    return result
                st = session._sync.stats
                fifo.append(session._sync.priority_applied)
                lateness.append(st.lateness_ns[: st.ticks].copy())
                for k, a in st.ages_ns.items():
                    ages.setdefault(k, []).append(a[: st.ticks].copy())
                if result.status == "saved":
                    lengths.append(result.frames)
                else:
                    print(f"attempt {attempt} {result.status} after {result.frames} frames: {result.reason}")
                return result

            session.record_episode = record_episode
            results = session.run()
            aw.flush()
        floor.__exit__(None, None, None)
        host = floor.result()
        wall, cpu = time.monotonic() - wall0, _cpu_s() - cpu0
        commits = list(writer.commit_seconds)
        late_ticks = sum(r.sync.get("late_ticks", 0) for r in results)
        missed = sum(r.sync.get("missed_ticks", 0) for r in results)

        # lerobot-record's pacing on the same streams, same per-frame work (the buffer append).
        cmp_s = 10.0 if args.quick else 30.0
        buf = EpisodeBuffer(rig.profile, int(cmp_s * fps) + 10)
        rel = relative_sleep_run(rig.streams(), fps, cmp_s, on_tick=lambda t: buf.append(t))
        rig.disconnect()

    late = np.concatenate(lateness) / 1e6 if lateness else np.zeros(1)
    rel_late = rel.lateness_ns[: rel.ticks] / 1e6
    figures = [
        ("rig backend", backend, "", ""),
        ("episodes saved", len(lengths), "", f"{n_episodes} asked"),
        ("faulted attempts", sum(r.status == "faulted" for r in results), "", "0"),
        ("frames per episode (min)", int(min(lengths)) if lengths else 0, "frames", f"= {frames} expected"),
        ("frames per episode (max)", int(max(lengths)) if lengths else 0, "frames", f"= {frames} expected"),
        ("tick thread SCHED_FIFO priority", settings.realtime_priority if all(fifo) and fifo else 0, "", "0: normal"),
        ("tick lateness p50", float(np.percentile(late, 50)), "ms", ""),
        ("tick lateness p99", float(np.percentile(late, 99)), "ms", "< 2 ms"),
        ("tick lateness max", float(late.max()), "ms", ""),
        ("ticks over 2 ms late", 100.0 * float((late > 2.0).mean()), "%", "under 1 % for p99 < 2 ms"),
        ("late ticks (> 5 ms)", int(late_ticks), "ticks", ""),
        ("missed ticks (>= 1 period)", int(missed), "ticks", "0"),
    ]
    figures += [
        ("host floor: bare 10 Hz loop lateness p50", host["p50_ms"], "ms", "idle process, same run"),
        ("host floor: lateness p99", host["p99_ms"], "ms", ""),
        ("host floor: lateness max", host["max_ms"], "ms", ""),
        ("host floor: wake-ups over 2 ms late", host["late_2ms_pct"], "%", "the VM's own stalls"),
        ("tick p99 / host floor p99", float(np.percentile(late, 99)) / max(host["p99_ms"], 1e-9), "x", "same run"),
    ]
    for k, parts in ages.items():
        a = np.concatenate(parts) / 1e6
        figures.append((f"sample age {k} p50", float(np.percentile(a, 50)), "ms", ""))
        figures.append((f"sample age {k} p99", float(np.percentile(a, 99)), "ms", ""))
    figures += [
        ("episode commit (writer thread) median", float(np.median(commits)) if commits else 0.0, "s", ""),
        ("episode commit max", float(max(commits)) if commits else 0.0, "s", ""),
        ("CPU use while recording", 100.0 * cpu / wall, "% of one core", ""),
        (f"relative-sleep loop frames in {cmp_s:g} s", int(rel.ticks), "frames", f"{int(cmp_s * fps)} ideal"),
        ("relative-sleep drift from the 10 Hz grid (end)", float(rel_late[-1]) if rel_late.size else 0.0, "ms", ""),
        (
            "absolute-deadline frames / relative-sleep frames (per s)",
            (fps if lengths else 0.0) / max(rel.ticks / cmp_s, 1e-9),
            "ratio",
            ">= 1",
        ),
    ]
    report("record", figures, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
