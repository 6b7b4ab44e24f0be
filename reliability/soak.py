"""`make soak`: continuous simulated recording with faults injected at random, and what it cost.

    .venv/bin/python reliability/soak.py                # 30 minutes
    .venv/bin/python reliability/soak.py --minutes 3

The recorder's own pieces run in this process, as tasa-record runs them: a `Rig` on the sim backend, a
`DatasetWriter` behind the `AsyncEpisodeWriter`, a `RecordingSession` with headless control. Every few
seconds (exponential gaps, `--fault_every_s` on average) `reliability.faults.RigFaults` injects a random
fault. A fault the rig cannot go on after (the leader unplugged, the hand's watchdog latched) or a full
disk ends the session; the harness then rebuilds the rig and reopens the dataset (repairing it), as a
person restarting tasa-record would. Every episode submitted is hashed as recorded and compared with what
the dataset holds at the end of each session; the hand's received frames are checked for PWM caps and
for torque off within the watchdog time after each stream stop. Reports ticks, late ticks, stale samples,
episodes aborted per fault type, episodes saved, data lost, RSS and CPU over time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import random
import resource
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from reliability.episodes import frames_digest, read_episode  # noqa: E402
from reliability.faults import FATAL, FAULTS, DiskFiller, HandSafetyMonitor, RigFaults  # noqa: E402

RESULTS = ROOT / "reliability" / "results"
# Torque-off allowance beyond the watchdog: the PD loop's receive poll and thread scheduling on a loaded host.
TORQUE_OFF_SLACK_S = 0.25


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class KeepingWriter:
    """Stands in for the session's AsyncEpisodeWriter: hashes each episode as recorded, by its saved index."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.kept: dict[int, tuple[str, int]] = {}
        self.errors: list[str] = []
        self._lock = threading.Lock()

    def submit(self, frames, record, ground_truth=None):
        digest = frames_digest(frames)
        fut = self.inner.submit(frames, record, ground_truth)

        def done(f) -> None:
            with self._lock:
                if f.exception() is None:
                    self.kept[f.result()] = digest
                else:
                    self.errors.append(str(f.exception()))

        fut.add_done_callback(done)
        return fut

    @property
    def pending(self) -> int:
        return self.inner.pending


class _Monitor:
    """RSS and CPU of this process every `every_s`, on the `soak-monitor` thread."""

    def __init__(self, every_s: float) -> None:
        self.every_s = every_s
        self.samples: list[dict] = []
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._cpu0 = self._cpu()
        self._thread = threading.Thread(target=self._run, name="soak-monitor", daemon=True)

    @staticmethod
    def _cpu() -> float:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime

    def _sample(self, last: tuple[float, float]) -> tuple[float, float]:
        now, cpu = time.monotonic(), self._cpu()
        dt = now - last[0]
        self.samples.append(
            {
                "t_s": round(now - self._t0, 1),
                "rss_mb": round(_rss_mb(), 1),
                "cpu_pct": round(100 * (cpu - last[1]) / dt, 1) if dt > 0 else 0.0,
                "threads": threading.active_count(),
            }
        )
        return now, cpu

    def _run(self) -> None:
        last = self._sample((self._t0, self._cpu0))
        while not self._stop.wait(self.every_s):
            last = self._sample(last)

    def start(self) -> _Monitor:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def _fault_params(kind: str, rng: random.Random, fault_after_s: float, watchdog_s: float, nth: int = 0) -> dict:
    """The injected fault's parameters; `nth` counts the earlier faults of this kind in the soak."""
    if kind == "xela_stall":
        return {"duration_s": rng.choice((0.2 * fault_after_s, 2 * fault_after_s, 4 * fault_after_s))}
    if kind == "xela_kill":
        return {"duration_s": rng.uniform(0.5, 2.0)}
    if kind in ("leader_drop", "leader_corrupt"):
        return {"duration_s": rng.uniform(1.0, 3.0), "rate": rng.choice((0.05, 0.3, 0.9))}
    if kind == "allegro_stop":
        # Short stops ride through; longer than the watchdog must turn torque off. They alternate, long first, so
        # every soak with an Allegro stop measures the torque-off time (with a seeded coin flip the 10-minute soak
        # drew five short stops and measured none).
        long_s = watchdog_s + rng.uniform(0.3, 1.0)
        return {"duration_s": long_s if nth % 2 == 0 else 0.3 * watchdog_s}
    if kind == "disk_full":
        return {"duration_s": rng.uniform(2.0, 4.0)}
    return {}


def run_session(
    root: Path, rng: random.Random, deadline: float, args, disk: DiskFiller, totals: dict, seed: int, log
) -> None:
    """One tasa-record-like session with faults until a fatal fault, a full disk or the deadline."""
    from tasa_data.datasets.tasks import get_task
    from tasa_data.datasets.writer import AsyncEpisodeWriter, DatasetWriter
    from tasa_data.recorders.control import HeadlessControl
    from tasa_data.recorders.rig import Rig
    from tasa_data.recorders.rig_config import RigConfig
    from tasa_data.recorders.session import RecordingSession, SessionSettings

    task = get_task("self_touch")
    writer = DatasetWriter(root, task.name, rig="sim").open()
    if writer.last_repair is not None and writer.last_repair.changed:
        totals["repairs"] += 1
    inner = AsyncEpisodeWriter(writer).start()
    keeping = KeepingWriter(inner)
    rig = Rig(RigConfig().with_backend(args.rig), task=task.name, seed=seed)
    control = HeadlessControl(printer=lambda m: log(f"  recorder: {m}") if args.verbose else None)
    settings = SessionSettings(
        episodes=10**9,
        episode_frames=max(1, round(args.episode_s * 10)),
        baseline_s=0.2,
        fault_after_s=args.fault_after_s,
        max_faults=3,
        seed=seed,
        keep_degraded=True,  # durability is soaked here, not freshness: the quality gate keeps, marked
    )
    events: list[tuple[int, str, dict]] = []  # (attempt index at injection, kind, params)
    session = None
    try:
        rig.connect()
        faults = RigFaults(rig)
        faults.disk = disk
        disk.attach_writer(writer)
        watchdog_s = float(rig.hand.config.watchdog_s)
        safety = HandSafetyMonitor(faults.allegro, rig.hand.pwm_caps, watchdog_s).start()
        session = RecordingSession(rig, keeping, task, {}, settings, control)
        th = threading.Thread(target=session.run, name="soak-session", daemon=True)
        th.start()
        end_session = False
        while th.is_alive():
            gap = rng.expovariate(1.0 / args.fault_every_s)
            t_next = time.monotonic() + gap
            while th.is_alive() and time.monotonic() < min(t_next, deadline):
                time.sleep(0.05)
            if not th.is_alive():
                break
            if time.monotonic() >= deadline or end_session:
                control.request_quit()
                break
            kind = rng.choice(args.faults)
            params = _fault_params(kind, rng, args.fault_after_s, watchdog_s, nth=totals["injected"][kind])
            err_before = rig.hand.health().get("error_frames", 0)
            ev = faults.inject(kind, **params)
            events.append((len(session.results), kind, params))
            totals["injected"][kind] += 1
            fatal = kind in FATAL
            if kind == "allegro_stop":
                limit = watchdog_s + TORQUE_OFF_SLACK_S
                long_stop = params["duration_s"] > watchdog_s
                fatal = long_stop
                time.sleep(max(limit, params["duration_s"]) + 0.3)
                dt = safety.torque_off_after(ev.start_ns, limit)
                if long_stop:
                    totals["torque_off_s"].append(dt)
                    if dt is None:
                        totals["problems"].append(f"torque not off within {limit:.3f} s of an Allegro stream stop")
                elif dt is not None:
                    totals["problems"].append(f"torque turned off by a {params['duration_s']:.2f} s stream gap")
            if kind == "can_errors":
                time.sleep(0.3)
                if rig.hand.health().get("error_frames", 0) < err_before + ev.params.get("count", 0):
                    totals["problems"].append("CAN error frames were not all counted by the driver")
            if fatal or kind == "disk_full":
                # Let the recorder see the fault (and, for the disk, finish the failed save), then restart.
                time.sleep(params.get("duration_s", 0.0) + 2.0)
                end_session = True
        th.join(60)
        inner.flush(120)
        faults.cancel()
        disk.free()
        safety.stop()
        totals["torque_frames"] += safety.torque_frames
        totals["max_abs_pwm"] = max(totals["max_abs_pwm"], safety.max_abs_pwm)
        totals["problems"] += safety.pwm_violations
    finally:
        with contextlib.suppress(Exception):
            inner.close(60)
        rig.disconnect()
        disk.free()
    totals["sessions"] += 1
    totals["save_errors"] += len(keeping.errors)
    # Attribute each faulted attempt to the latest fault injected before or during it.
    for i, r in enumerate(session.results if session is not None else []):
        s = r.sync or {}
        totals["ticks"] += s.get("ticks", 0)
        totals["late_ticks"] += s.get("late_ticks", 0)
        for k, v in (s.get("stale") or {}).items():
            totals["stale"][k] += v
        totals["attempts"][r.status] += 1
        if r.status == "faulted":
            cause = [kind for at, kind, _ in events if at <= i]
            totals["aborted_by_fault"][cause[-1] if cause else "none injected"] += 1
    # Data check: what each saved episode holds now against the hash of what was recorded.
    for idx, digest in keeping.kept.items():
        arrays = read_episode(root, idx)
        if arrays is None or frames_digest(arrays) != digest:
            totals["lost"].append(idx)
    totals["saved"] += len(keeping.kept)


def soak(args, log=print) -> dict:
    logging.getLogger("tasa_data").setLevel(logging.CRITICAL if not args.verbose else logging.WARNING)
    rng = random.Random(args.seed)
    t0 = time.monotonic()
    deadline = t0 + args.minutes * 60
    point = DiskFiller.mount_tmpfs(args.disk_mb) if "disk_full" in args.faults else None
    tmp = tempfile.mkdtemp(prefix="tasa-soak-")
    root = (point or Path(tmp)) / "self_touch"
    disk = DiskFiller(root, point)
    totals: dict = {
        "sessions": 0,
        "repairs": 0,
        "ticks": 0,
        "late_ticks": 0,
        "stale": Counter(),
        "attempts": Counter(),
        "aborted_by_fault": Counter(),
        "injected": Counter(),
        "saved": 0,
        "lost": [],
        "save_errors": 0,
        "torque_off_s": [],
        "torque_frames": 0,
        "max_abs_pwm": 0,
        "problems": [],
    }
    monitor = _Monitor(args.sample_every_s).start()
    session_seed = args.seed * 1000
    try:
        while time.monotonic() < deadline - 5:
            run_session(root, rng, deadline, args, disk, totals, session_seed, log)
            session_seed += 100
            log(
                f"soak {(time.monotonic() - t0) / 60:.1f}/{args.minutes:g} min: {totals['sessions']} sessions, "
                f"{totals['saved']} saved, {sum(totals['injected'].values())} faults, lost {len(totals['lost'])}, "
                f"RSS {_rss_mb():.0f} MB"
            )
        recording_samples = len(monitor.samples)  # the final check loads the whole dataset: not recording
        from tasa_data.datasets.check import check_dataset

        report = check_dataset(root)
        totals["problems"] += [f"check: {p}" for p in report.problems]
        episodes_in_dataset = report.episodes
    finally:
        monitor.stop()
        if point is not None:
            DiskFiller.unmount(point)
        with contextlib.suppress(OSError):
            import shutil

            shutil.rmtree(tmp)
    # Memory and CPU figures cover the recording only (the closing dataset check is reported by rss_mb_end).
    rec = monitor.samples[: locals().get("recording_samples") or len(monitor.samples)]
    rss = [s["rss_mb"] for s in rec]
    cpu = [s["cpu_pct"] for s in rec[1:]] or [0.0]
    half = len(rss) // 2
    offs = [x for x in totals["torque_off_s"] if x is not None]
    return {
        "kind": "soak",
        "minutes": args.minutes,
        "rig": args.rig,
        "disk": "tmpfs" if point is not None else "simulated ENOSPC (no mount here)",
        "sessions": totals["sessions"],
        "ticks": totals["ticks"],
        "late_ticks": totals["late_ticks"],
        "stale_samples": dict(totals["stale"]),
        "attempts": dict(totals["attempts"]),
        "episodes_saved": totals["saved"],
        "episodes_in_dataset": episodes_in_dataset,
        "saved_episodes_lost": len(totals["lost"]),
        "save_errors": totals["save_errors"],
        "faults_injected": dict(totals["injected"]),
        "episodes_aborted_by_fault": dict(totals["aborted_by_fault"]),
        "dataset_repairs": totals["repairs"],
        "torque_off_s_max": round(max(offs), 4) if offs else None,
        "torque_off_missed": sum(x is None for x in totals["torque_off_s"]),
        "torque_frames_checked": totals["torque_frames"],
        "max_abs_pwm": totals["max_abs_pwm"],
        "rss_mb_start": rss[0] if rss else None,
        "rss_mb_end": rss[-1] if rss else None,
        "rss_mb_after_final_check": monitor.samples[-1]["rss_mb"] if monitor.samples else None,
        "rss_mb_max": max(rss) if rss else None,
        "rss_growth_mb_second_half": round(rss[-1] - rss[half], 1) if rss else None,
        "cpu_pct_mean": round(sum(cpu) / len(cpu), 1),
        "cpu_pct_max": max(cpu),
        "samples": monitor.samples,
        "problems": totals["problems"],
    }


def print_summary(s: dict) -> None:
    print("\n" + "=" * 72 + f"\nSOAK ({s['minutes']:g} min, {s['rig']} rig, disk: {s['disk']})\n" + "=" * 72)
    rows = [
        ("sessions (rig rebuilt after fatal faults)", s["sessions"]),
        ("ticks", s["ticks"]),
        ("late ticks", s["late_ticks"]),
        ("stale samples", s["stale_samples"]),
        ("attempts by status", s["attempts"]),
        ("faults injected", s["faults_injected"]),
        ("episodes aborted by fault", s["episodes_aborted_by_fault"]),
        ("episodes saved", s["episodes_saved"]),
        ("saved episodes lost (goal 0)", s["saved_episodes_lost"]),
        ("save errors (disk full)", s["save_errors"]),
        ("torque off after stream stop, max (s)", s["torque_off_s_max"]),
        ("torque off missed (goal 0)", s["torque_off_missed"]),
        ("PWM frames checked / max |PWM|", f"{s['torque_frames_checked']} / {s['max_abs_pwm']}"),
        ("RSS MB start / end / max", f"{s['rss_mb_start']} / {s['rss_mb_end']} / {s['rss_mb_max']}"),
        ("RSS growth over the second half (MB)", s["rss_growth_mb_second_half"]),
        ("CPU % mean / max", f"{s['cpu_pct_mean']} / {s['cpu_pct_max']}"),
        ("problems (goal 0)", len(s["problems"])),
    ]
    for name, value in rows:
        print(f"  {name:<42} {value}")
    for p in s["problems"][:20]:
        print(f"    - {p}")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="Continuous simulated recording with random faults.")
    ap.add_argument("--minutes", type=float, default=30.0, help="how long (default 30)")
    ap.add_argument("--rig", default="sim", choices=("sim", "fake"))
    ap.add_argument("--episode_s", type=float, default=2.0, help="episode length (s)")
    ap.add_argument("--fault_every_s", type=float, default=6.0, help="mean time between faults (s)")
    ap.add_argument("--fault_after_s", type=float, default=0.5, help="stale time that stops an episode (s)")
    ap.add_argument("--faults", nargs="*", default=list(FAULTS), help=f"fault kinds: {', '.join(FAULTS)}")
    ap.add_argument("--disk_mb", type=int, default=256, help="size of the small tmpfs for the disk-full fault")
    ap.add_argument("--sample_every_s", type=float, default=5.0, help="RSS/CPU sampling period (s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--verbose", action="store_true", help="print the recorder's messages")
    ap.add_argument("--json", default=str(RESULTS / "soak.json"), help="report file ('' for none)")
    args = ap.parse_args(argv)
    bad = [f for f in args.faults if f not in FAULTS]
    if bad:
        ap.error(f"unknown faults {bad}; choose from {', '.join(FAULTS)}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    summary = soak(args)
    print_summary(summary)
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
        print(f"soak: report in {out}")
        from reliability.summary import print_table, reliability_rows

        print_table(reliability_rows(out.parent))
    ok = summary["saved_episodes_lost"] == 0 and not summary["problems"]
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
