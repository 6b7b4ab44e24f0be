"""Recording benchmark: the 10 Hz clock and the samples it takes, each judged against the host's own floor.

Records back-to-back episodes through the real session, writer thread included, in four passes:
- `sim`: the simulated rig (the world and the simulated devices, in their sim-world process with `--readers process`,
  as threads of the recorder with `--readers thread`), self-touch or, with `--sim_task pencil` (coin, clip), the
  expert demonstrating the task's first training cell;
- `sim+busy`: the simulated rig with two busy processes beside it;
- `fake`: the wire-level fakes without the world (closer to a real rig);
- `fake+hog`: the fake rig while a thread of the recorder holds the GIL for tens of ms five times a second;
- `fake+busy`: the fake rig with two busy processes (`python3 -c "while True: pass"`) beside it.
Episodes rotate between the clocks (`--clocks`: the tick process with its 2 ms spin, with a 10 ms spin, and a
thread of the recorder), so every clock sees the same minutes. Through each pass a bare 10 Hz deadline loop
runs in an otherwise idle process at the tick's priority (the host floor, tasa_data/recorders/host_floor.py,
with the kernel's CPU pressure): no loop of ours can be more punctual than it.

Per pass and clock it prints tick lateness p99 next to the floor's p99 (same pass), missed ticks next to the
floor's missed periods, and per stream the sample age p99 next to the stream's period (from the rig config,
as the quality gate uses it); then a Markdown table of the same figures. The quality gate keeps degraded
episodes here (they are counted), so a pass always runs to its end.

    python benchmarks/bench_record.py [--pass_s 60] [--episode_s 10] [--passes sim,fake,fake+hog,fake+busy]
    python benchmarks/bench_record.py --passes sim --sim_task pencil --compare_s 0   # the sim-world CPU on pencil
    make bench BENCH=record BENCH_ARGS="--pass_s 30"
"""

from __future__ import annotations

import contextlib
import os
import resource
import subprocess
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
CLOCKS = {"process": ("process", 0.002), "process-10ms": ("process", 0.010), "thread": ("thread", 0.002)}
PASSES = ("sim", "sim+busy", "fake", "fake+hog", "fake+busy")
BUSY = "while True: pass"
READERS = ("process", "thread")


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


@contextlib.contextmanager
def busy_processes(n: int):
    """n CPU-bound processes beside the recorder (normal priority), stopped by their pids afterwards."""
    procs = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(n)]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def _record_pass(
    tag: str,
    total_s: float,
    episode_s: float,
    clocks: list[str],
    compare_s: float = 0.0,
    readers: str = "process",
    sim_task: str = "self_touch",
) -> dict:
    """Record total_s of back-to-back episodes for one pass; with compare_s, then lerobot-record's pacing.

    readers: RigConfig.reader_isolation, where the leader's and XELA's readers run ("process": each in its own)."""
    from tasa_data.datasets.tasks import get_task
    from tasa_data.datasets.writer import AsyncEpisodeWriter, DatasetWriter
    from tasa_data.recorders.control import HeadlessControl
    from tasa_data.recorders.episode import EpisodeBuffer
    from tasa_data.recorders.quality import rig_periods_ms
    from tasa_data.recorders.rig import Rig
    from tasa_data.recorders.rig_config import RigConfig
    from tasa_data.recorders.session import RecordingSession, SessionSettings
    from tasa_data.recorders.sync import relative_sleep_run

    backend = "sim" if tag.startswith("sim") else "fake"
    frames = int(episode_s * FPS)
    n_episodes = max(int(total_s // episode_s), len(clocks))
    # The sim passes' task (--sim_task): an object task on its first training cell, as a recorded demonstration.
    task = get_task(sim_task if backend == "sim" else "self_touch")
    condition = next(c for c in task.conditions() if task.is_train(c))  # self-touch: its one empty condition
    late: dict[str, list[np.ndarray]] = {c: [] for c in clocks}
    ages: dict[str, dict[str, list[np.ndarray]]] = {c: {} for c in clocks}
    missed = dict.fromkeys(clocks, 0)
    statuses: list[str] = []
    degraded = 0
    rel = None
    load = GilHog() if tag == "fake+hog" else busy_processes(2) if tag.endswith("+busy") else contextlib.nullcontext()
    with tempfile.TemporaryDirectory() as tmp:
        # Open the writer first, as tasa-record does: its imports (torch, datasets) hold the GIL for a while.
        writer = DatasetWriter(Path(tmp) / "bench", task.name, fps=FPS, rig=backend).open()
        import gc

        gc.collect()  # as tasa-record does before the devices connect
        rig_config = RigConfig().with_backend(backend)
        rig_config.reader_isolation = readers
        rig = Rig(rig_config, task=task.name, condition=condition).connect()
        periods = rig_periods_ms(rig.config)
        settings = SessionSettings(
            episodes=n_episodes, episode_frames=frames, baseline_s=0.5, progress_every_s=1e9, keep_degraded=True
        )
        control = HeadlessControl(printer=lambda m: None)
        floor = HostFloor(period_s=1.0 / FPS, realtime_priority=settings.realtime_priority)
        fifo: list[bool] = []
        with load as hog, floor, AsyncEpisodeWriter(writer) as aw:
            wall0, cpu0 = time.monotonic(), _cpu_s()
            hand0 = _hand_sets(rig)
            session = RecordingSession(rig, aw, task, condition, settings, control)
            orig_record = session.record_episode

            def record_episode(attempt: int, saved: int):
                nonlocal degraded
                session._sync = None
                clock = clocks[attempt % len(clocks)]
                session.settings.tick_isolation, session.settings.tick_spin_s = CLOCKS[clock]
                result = orig_record(attempt, saved)
                statuses.append(result.status)
                if session._sync is None:
                    print(f"[{tag}] attempt {attempt} did not start: {result.reason}", file=sys.stderr)
                    return result
                st = session._sync.stats
                fifo.append(session._sync.priority_applied)
                late[clock].append(st.lateness_ns[: st.ticks].copy())
                missed[clock] += st.missed_ticks
                for k, a in st.ages_ns.items():
                    ages[clock].setdefault(k, []).append(a[: st.ticks].copy())
                degraded += bool((result.sync.get("quality") or {}).get("degraded"))
                if result.status != "saved":
                    print(f"[{tag}] attempt {attempt} {result.status} after {result.frames} frames: {result.reason}")
                return result

            session.record_episode = record_episode  # type: ignore[method-assign]
            session.run()
            hand1 = _hand_sets(rig)
            aw.flush()
            wall, cpu = time.monotonic() - wall0, _cpu_s() - cpu0
        if compare_s:
            # lerobot-record's pacing on the same streams, same per-frame work (the buffer append).
            buf = EpisodeBuffer(rig.profile, int(compare_s * FPS) + 10)
            rel = relative_sleep_run(rig.streams(), FPS, compare_s, on_tick=lambda t: buf.append(t))
        rig.disconnect()
    return {
        "tag": tag,
        "readers": readers,
        "asked": n_episodes,
        "statuses": statuses,
        "degraded": degraded,
        "late": {c: np.concatenate(v) / 1e6 if v else np.zeros(0) for c, v in late.items()},
        "ages": {c: {k: np.concatenate(v) / 1e6 for k, v in d.items()} for c, d in ages.items()},
        "missed": missed,
        "periods": periods,
        "fifo": settings.realtime_priority if fifo and all(fifo) else 0,
        "commits": list(writer.commit_seconds),
        "cpu_pct": 100.0 * cpu / max(wall, 1e-9),
        "floor": floor.result(),
        "rel": rel,
        "hog_ms": list(hog.held_ms) if isinstance(hog, GilHog) else [],
        "hand_hz": None if hand0 is None or hand1 is None else (hand1[0] - hand0[0]) / max(hand1[1] - hand0[1], 1e-9),
        "sim_cpu_pct": _sim_cpu_pct(hand0, hand1),
        "sim_ctx_per_s": _sim_ctx_per_s(hand0, hand1),
    }


def _sim_cpu_pct(a: tuple | None, b: tuple | None) -> float | None:
    """The sim-world process's CPU over the pass (% of one core): the world and the three fakes' wire work."""
    if a is None or b is None or a[2] is None or b[2] is None:
        return None
    return 100.0 * (b[2] - a[2]) / max(b[1] - a[1], 1e-9)


def _sim_ctx_per_s(a: tuple | None, b: tuple | None) -> float | None:
    """The sim-world process's context switches per second over the pass: a steadier measure of its wake-ups than
    its CPU share on a host whose speed varies."""
    if a is None or b is None or a[3] is None or b[3] is None:
        return None
    return (b[3] - a[3]) / max(b[1] - a[1], 1e-9)


def _hand_sets(rig) -> tuple[int, float, float | None, float | None] | None:
    """(position sets the simulated hand has sent, monotonic s, the sim-world process's CPU s and context switches, each
    None where the world runs in this process) on the sim rig; else None."""
    sim = rig.sim
    if sim is None:
        return None
    st = sim.stats()  # the sim-world process's stats carry the hand's stream figures and its CPU
    if "pose_sets_sent" not in st:
        st = sim.allegro.stream_stats()  # the world's threads in this process
    return int(st["pose_sets_sent"]), time.monotonic(), st.get("process_cpu_s"), st.get("process_ctx_switches")


def _p99(a: np.ndarray) -> float:
    return float(np.percentile(a, 99)) if a.size else 0.0


def _pass_figures(p: dict) -> list[tuple]:
    tag, host = p["tag"], p["floor"]
    psi = host["cpu_pressure_pct"]
    figures: list[tuple] = [
        (f"[{tag}] episodes saved", p["statuses"].count("saved"), "", f"{len(p['statuses'])} attempts"),
        (f"[{tag}] episodes degraded (quality gate)", p["degraded"], "", "kept and marked in this bench"),
        (f"[{tag}] floor: bare 10 Hz loop late p99", host["p99_ms"], "ms", f"max {host['max_ms']:.1f} ms"),
        (f"[{tag}] floor: missed periods", host["missed_periods"], "", f"of {host['wakeups']} wake-ups"),
        (f"[{tag}] floor: CPU pressure", -1.0 if psi is None else psi, "%", "time a runnable task waited"),
        (
            f"[{tag}] floor: steal",
            -1.0 if host.get("steal_pct") is None else host["steal_pct"],
            "%",
            "the hypervisor kept the vCPUs off",
        ),
        (f"[{tag}] tick SCHED_FIFO priority", p["fifo"], "", "0: normal"),
        (f"[{tag}] recorder CPU", p["cpu_pct"], "% of a core", ""),
    ]
    for clock, a in p["late"].items():
        if not a.size:
            continue
        figures += [
            (f"[{tag}/{clock}] tick lateness p99", _p99(a), "ms", f"floor p99 {host['p99_ms']:.2f} ms, goal +1 ms"),
            (f"[{tag}/{clock}] missed ticks", p["missed"][clock], "", f"floor missed {host['missed_periods']}"),
        ]
        for stream, ages in sorted(p["ages"][clock].items()):
            period = p["periods"].get(stream)
            goal = f"period {period:.1f} ms, goal <= {period + 2:.1f} ms" if period else ""
            figures.append((f"[{tag}/{clock}] {stream} age p99", _p99(ages), "ms", goal))
    if p.get("hand_hz") is not None:
        figures.append((f"[{tag}] simulated hand stream", p["hand_hz"], "Hz", "nominal 333 Hz, goal >= 300"))
    if p.get("sim_cpu_pct") is not None:
        figures.append((f"[{tag}] sim-world process CPU", p["sim_cpu_pct"], "% of a core",
                        "the MuJoCo world and the three fakes; 3x headroom on one core: <= 33 %"))  # fmt: skip
    if p.get("sim_ctx_per_s") is not None:
        figures.append((f"[{tag}] sim-world context switches", p["sim_ctx_per_s"], "/s", "its threads' wake-ups"))
    if p["hog_ms"]:
        h = p["hog_ms"]
        figures.append((f"[{tag}] GIL held by the hog, median", float(np.median(h)), "ms", f"{len(h)} times"))
    return figures


def _table(passes: list[dict]) -> str:
    """The figures as a Markdown table (for docs/recording.md)."""
    streams = sorted({s for p in passes for d in p["ages"].values() for s in d})
    head = ["pass", "clock", "ticks", "lateness p99", "floor p99", "missed", "floor missed", "CPU pressure",
            "steal", "load"]  # fmt: skip
    head += [f"{s} age p99 (period)" for s in streams]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in passes:
        host = p["floor"]
        psi = "n/a" if host["cpu_pressure_pct"] is None else f"{host['cpu_pressure_pct']:.0f} %"
        for clock, a in p["late"].items():
            if not a.size:
                continue
            row = [p["tag"], clock, str(a.size), f"{_p99(a):.2f} ms", f"{host['p99_ms']:.2f} ms"]
            steal = "n/a" if host.get("steal_pct") is None else f"{host['steal_pct']:.1f} %"
            row += [str(p["missed"][clock]), str(host["missed_periods"]), psi, steal]
            row.append("{:.1f}-{:.1f}".format(*p["load"]) if p.get("load") else "-")
            for s in streams:
                ages = p["ages"][clock].get(s)
                period = p["periods"].get(s)
                cell = "-" if ages is None else f"{_p99(ages):.1f} ms"
                row.append(cell + (f" ({period:.1f})" if period else ""))
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def _flags(ap) -> None:
    ap.add_argument("--pass_s", type=float, default=60.0, help="seconds of recording per pass (default 60)")
    ap.add_argument("--episode_s", type=float, default=10.0, help="episode length (default 10 s)")
    ap.add_argument("--passes", default=",".join(PASSES), help=f"comma-separated, of {', '.join(PASSES)}")
    ap.add_argument("--clocks", default=",".join(CLOCKS), help=f"comma-separated, of {', '.join(CLOCKS)}")
    ap.add_argument("--compare_s", type=float, default=10.0, help="lerobot-record pacing after the fake pass (0: off)")
    ap.add_argument(
        "--readers",
        default="process",
        help="comma-separated, of process, thread: where the leader and XELA readers run (each pass once per value)",
    )
    ap.add_argument(
        "--sim_task",
        default="self_touch",
        choices=["self_touch", "pencil", "coin", "clip"],
        help="the sim passes' task (an object task on its first training cell; default self_touch)",
    )


def main() -> int:
    args = parse_args(__doc__.splitlines()[0], _flags)
    from tasa_data.recorders.rig_context import simrig_class

    pass_s, episode_s = (20.0, 5.0) if args.quick else (args.pass_s, args.episode_s)
    tags = [t.strip() for t in args.passes.split(",") if t.strip()]
    clocks = [c.strip() for c in args.clocks.split(",") if c.strip()]
    readers = [r.strip() for r in args.readers.split(",") if r.strip()]
    bad = [t for t in tags if t not in PASSES] + [c for c in clocks if c not in CLOCKS]
    bad += [r for r in readers if r not in READERS]
    if bad:
        print(
            f"bench_record: unknown pass, clock or readers {bad}; passes {PASSES}, clocks {tuple(CLOCKS)}, "
            f"readers {READERS}",
            file=sys.stderr,
        )
        return 2
    if simrig_class() is None:
        tags = [t for t in tags if not t.startswith("sim")]
    print(
        f"bench_record: passes {tags}, {pass_s:g} s each, {episode_s:g} s episodes, clocks {clocks}, readers {readers}",
        flush=True,
    )
    passes: list[dict] = []
    failed: list[str] = []
    for tag in tags:
        for mode in readers:
            label = tag if len(readers) == 1 else f"{tag}, {mode} readers"
            t0 = time.monotonic()
            up = os.getloadavg()[0]
            compare = args.compare_s if tag == "fake" and mode == readers[0] else 0.0
            try:
                p = _record_pass(
                    tag, pass_s, episode_s, clocks, compare_s=compare, readers=mode, sim_task=args.sim_task
                )
            except Exception as e:  # a rig that does not connect: the other passes still run
                print(f"[{label}] pass FAILED: {e}", file=sys.stderr)
                failed.append(label)
                continue
            p["tag"], p["load"] = label, (up, os.getloadavg()[0])
            passes.append(p)
            print(f"[{label}] pass done in {time.monotonic() - t0:.0f} s (load {up:.1f} -> {os.getloadavg()[0]:.1f})")
    figures: list[tuple] = []
    for p in passes:
        figures += _pass_figures(p)
    commits = [c for p in passes for c in p["commits"]]
    if commits:
        figures.append(("episode commit (writer thread) median", float(np.median(commits)), "s", ""))
    rel = next((p["rel"] for p in passes if p["rel"] is not None), None)
    if rel is not None:
        rel_late = rel.lateness_ns[: rel.ticks] / 1e6
        figures += [
            (
                f"relative-sleep loop frames in {args.compare_s:g} s",
                int(rel.ticks),
                "frames",
                f"{args.compare_s * FPS:g}",
            ),
            ("relative-sleep drift from the 10 Hz grid (end)", float(rel_late[-1]) if rel_late.size else 0.0, "ms", ""),
        ]
    report("record", figures, args.json)
    print("\n" + _table(passes))
    if failed:
        print(f"\npasses that did not run: {', '.join(failed)}")
    print(f"\nload average now {os.getloadavg()[0]:.2f} / {os.getloadavg()[1]:.2f} / {os.getloadavg()[2]:.2f}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
