"""Allegro PD loop against the simulated hand: cycles/s and latency from 4th position frame to 4th torque frame.

Latency is the driver's own figure: `time.monotonic_ns()` in the `allegro-pd` thread right after `bus.recv()`
returned the 4th finger frame, to right after the 4th SET_TORQUE `bus.send()` returned. The delay before that
(the hand's send timestamp `msg.timestamp` to the loop waking) is reported separately as rx delay.

Phases, each with a fresh hand and driver (SCHED_FIFO for the PD thread where permitted):
  external_process  the headline: the simulated hand in its own process behind the CAN link
                    (`tasa_data.drivers.allegro.can_link`), as a real hand sits behind the kernel; the driver with
                    its PD loop in its own process (pd_isolation="process"); a numpy busy thread in the caller
                    as the recorder's load. A probe process measures the machine's scheduling floor meanwhile.
  external_process_nort  the same without SCHED_FIFO (a rig user without CAP_SYS_NICE)
  external_thread   the same hand, the PD loop as a thread of the loaded caller (pd_isolation="thread")
  idle / loaded     the hand on an in-process virtual bus, no load / the busy thread (GIL switch 0.1 ms)
  loaded_gil5ms     the same with Python's default 5 ms GIL switch interval (gil_switch_interval_s=None)
and a micro-benchmark of one cycle's arithmetic, plain Python floats vs numpy on 16 values.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import HostFloor, parse_args, report

from tasa_data.drivers.allegro.can_link import INTERFACE, CanLinkBus, link_pair
from tasa_data.drivers.allegro.driver import AllegroConfig
from tasa_data.drivers.allegro.fake import SimulatedAllegro
from tasa_data.drivers.allegro.process import make_allegro_hand
from tasa_data.hand import DEFAULT_PROFILE

GIL = AllegroConfig.gil_switch_interval_s  # the driver's default


def _cpu_load(stop: threading.Event, counter: list[int]) -> None:
    """A recorder-like numpy busy loop: many small-array operations, so the GIL is mostly held."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal(DEFAULT_PROFILE.n_tactile)
    while not stop.is_set():
        b = a * 1.0001 + 0.5
        a = np.tanh(b - b.mean())
        counter[0] += 1


def _external_hand(own: str, peer: str, ready, stop, stats_q) -> None:
    """Child process: a SimulatedAllegro listening on the CAN link until `stop` is set; returns its stream stats."""
    bus = CanLinkBus(own)
    with SimulatedAllegro("link", bus=bus) as sim:
        ready.set()
        stop.wait()
        stats = sim.stream_stats()
    stats["link_frames_dropped"] = bus.frames_dropped
    bus.shutdown()
    stats_q.put(stats)


def _phase(
    name: str, seconds: float, load: bool, gil: float | None, external: str | None = None, rt: bool = True
) -> dict:
    channel = f"bench-allegro-{name}-{time.monotonic_ns()}"
    stop = threading.Event()
    loops = [0]
    loader = threading.Thread(target=_cpu_load, args=(stop, loops), name="bench-cpu-load", daemon=True)
    cfg = AllegroConfig(
        interface="virtual",
        channel=channel,
        watchdog_s=1.0,
        stale_target_s=3600.0,
        gil_switch_interval_s=gil,
        realtime_priority=AllegroConfig.realtime_priority if rt else 0,
    )
    stats_q = None
    with contextlib.ExitStack() as stack:
        if external is not None:
            tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="tasa-bench-"))
            mine, theirs = link_pair(tmp)
            ctx = mp.get_context("spawn")
            ready, child_stop, stats_q = ctx.Event(), ctx.Event(), ctx.Queue()
            child = ctx.Process(target=_external_hand, args=(theirs, mine, ready, child_stop, stats_q), daemon=True)
            child.start()
            stack.callback(child.join, 5.0)
            stack.callback(child_stop.set)
            if not ready.wait(30.0):
                raise RuntimeError("the external simulated hand did not start")
            cfg = dataclasses.replace(
                cfg, interface=INTERFACE, channel=mine, bus_kwargs={"peer": theirs}, pd_isolation=external
            )
            sim = None
        else:
            sim = stack.enter_context(SimulatedAllegro(channel))
        hand = stack.enter_context(make_allegro_hand(cfg))
        home = DEFAULT_PROFILE.home_pose_all
        if load:
            loader.start()
        t0 = time.monotonic()
        c0 = hand.health()["cycles"]
        # Keep a moving target so the loop does real work; sample at 100 Hz like a teleop loop.
        while time.monotonic() - t0 < seconds:
            t = time.monotonic() - t0
            hand.set_targets(home + 0.2 * np.sin(2 * np.pi * 0.5 * t))
            time.sleep(0.01)
        elapsed = time.monotonic() - t0
        h = hand.health()
        stats = sim.stream_stats() if sim is not None else None
        stop.set()
        if load:
            loader.join()
    if stats is None:
        stats = stats_q.get(timeout=10.0)
    return {
        "cycles_per_s": (h["cycles"] - c0) / elapsed,
        "p50": h["latency_us_p50"],
        "p99": h["latency_us_p99"],
        "max": h["latency_us_max"],
        "rx_p99": h["rx_delay_us_p99"],
        "sim_late": stats["late_periods"],
        "sim_late_sets": stats["late_sets"],
        "sim_rate": stats["rate_hz"],
        "incomplete": h["incomplete_cycles"],
        "realtime": bool(h.get("realtime")),
        "load_loops_per_s": loops[0] / elapsed,
    }


def _micro(n_iter: int) -> tuple[float, float]:
    """us per cycle of the filter + rate limit + PD + clip arithmetic: plain floats vs numpy (16 values)."""
    n = len(DEFAULT_PROFILE.all_joint_names)
    caps = tuple(DEFAULT_PROFILE.pwm_caps_all.tolist())
    raw, qp, qf, vp, vf, tgt = ([0.1] * n for _ in range(6))
    goal, kp, kd = [0.3] * n, [600.0] * n, [15.0] * n
    pwm = [0] * n
    t0 = time.perf_counter()
    for _ in range(n_iter):
        for i in range(n):
            x = raw[i]
            f = 0.6 * qf[i] + 0.2 * qp[i] + 0.2 * x
            v = (f - qf[i]) * 333.0
            vf[i] = 0.6 * vf[i] + 0.2 * vp[i] + 0.2 * v
            vp[i], qf[i], qp[i] = v, f, x
            d = goal[i] - tgt[i]
            t = tgt[i] + (0.02 if d > 0.02 else -0.02 if d < -0.02 else d)
            tgt[i] = t
            u = kp[i] * (t - f) - kd[i] * vf[i]
            c = caps[i]
            pwm[i] = c if u > c else -c if u < -c else round(u)
    t_py = (time.perf_counter() - t0) / n_iter * 1e6
    a_raw, a_qp, a_qf, a_vp, a_vf, a_tgt = (np.full(n, 0.1) for _ in range(6))
    a_goal, a_kp, a_kd, a_caps = np.full(n, 0.3), np.full(n, 600.0), np.full(n, 15.0), np.asarray(caps)
    t0 = time.perf_counter()
    for _ in range(n_iter):
        f = 0.6 * a_qf + 0.2 * a_qp + 0.2 * a_raw
        v = (f - a_qf) * 333.0
        a_vf = 0.6 * a_vf + 0.2 * a_vp + 0.2 * v
        a_vp, a_qf, a_qp = v, f, a_raw
        a_tgt = a_tgt + np.clip(a_goal - a_tgt, -0.02, 0.02)
        u = a_kp * (a_tgt - f) - a_kd * a_vf
        out = np.rint(np.clip(u, -a_caps, a_caps)).astype(np.int16).tolist()
    del out
    t_np = (time.perf_counter() - t0) / n_iter * 1e6
    return t_py, t_np


def main() -> int:
    args = parse_args(__doc__.splitlines()[0])
    seconds = 3.0 if args.quick else 25.0
    idle = _phase("idle", seconds / 2, load=False, gil=GIL)
    loaded = _phase("loaded", seconds, load=True, gil=GIL)
    loaded5 = _phase("loaded_gil5ms", seconds / 2, load=True, gil=None)
    ext_thread = _phase("external_thread", seconds, load=True, gil=GIL, external="thread")
    ext_nort = _phase("external_process_nort", seconds / 2, load=True, gil=GIL, external="process", rt=False)
    with HostFloor() as floor:
        ext = _phase("external_process", seconds, load=True, gil=GIL, external="process")
    host = floor.result()
    t_py, t_np = _micro(2_000 if args.quick else 20_000)
    goal_lat = "goal p99 < 1000 us"
    figures = [
        ("cycles/s (loaded, PD process)", ext["cycles_per_s"], "Hz", "goal 333 sustained"),
        ("latency p50 (loaded, PD process)", ext["p50"], "us", ""),
        ("latency p99 (loaded, PD process)", ext["p99"], "us", goal_lat),
        ("latency max (loaded, PD process)", ext["max"], "us", ""),
        ("rx delay p99 (loaded, PD process)", ext["rx_p99"], "us", "hand send -> PD loop"),
        ("incomplete cycles (loaded, PD process)", ext["incomplete"], "cycles", "0"),
        ("hand sets sent late (loaded, PD process)", ext["sim_late_sets"], "sets", "simulated hand caught up"),
        ("hand periods skipped (loaded, PD process)", ext["sim_late"], "periods", "backlog over 32 sets"),
        ("SCHED_FIFO applied (PD process)", int(ext["realtime"]), "bool", "needs root or CAP_SYS_NICE"),
        ("host floor: 1 ms sleep lateness p99", host["p99_ms"], "ms", "idle probe process, same phase"),
        ("host floor: lateness max", host["max_ms"], "ms", ""),
        ("host floor: time in stalls > 2 ms", host["stalled_pct"], "%", "VM paused by the host"),
        ("cycles/s (loaded, PD process, no SCHED_FIFO)", ext_nort["cycles_per_s"], "Hz", ""),
        ("latency p99 (loaded, PD process, no SCHED_FIFO)", ext_nort["p99"], "us", goal_lat),
        ("latency max (loaded, PD process, no SCHED_FIFO)", ext_nort["max"], "us", ""),
        ("cycles/s (loaded, PD thread, external hand)", ext_thread["cycles_per_s"], "Hz", ""),
        ("latency p99 (loaded, PD thread, external hand)", ext_thread["p99"], "us", goal_lat),
        ("latency max (loaded, PD thread, external hand)", ext_thread["max"], "us", ""),
        ("p99 ratio PD thread / PD process", ext_thread["p99"] / max(ext["p99"], 1e-9), "x", "same run"),
        ("cycles/s (loaded, GIL 0.1 ms)", loaded["cycles_per_s"], "Hz", "in-process sim"),
        ("latency p50 (loaded, GIL 0.1 ms)", loaded["p50"], "us", ""),
        ("latency p99 (loaded, GIL 0.1 ms)", loaded["p99"], "us", goal_lat),
        ("latency max (loaded, GIL 0.1 ms)", loaded["max"], "us", ""),
        ("rx delay p99 (loaded, GIL 0.1 ms)", loaded["rx_p99"], "us", "bus timestamp -> reader"),
        ("incomplete cycles (loaded, GIL 0.1 ms)", loaded["incomplete"], "cycles", "0"),
        ("cycles/s (idle)", idle["cycles_per_s"], "Hz", ""),
        ("latency p50 (idle)", idle["p50"], "us", ""),
        ("latency p99 (idle)", idle["p99"], "us", ""),
        ("cycles/s (loaded, GIL 5 ms default)", loaded5["cycles_per_s"], "Hz", ""),
        ("latency p99 (loaded, GIL 5 ms default)", loaded5["p99"], "us", ""),
        ("p99 ratio GIL 5 ms / 0.1 ms", loaded5["p99"] / max(loaded["p99"], 1e-9), "x", "same run"),
        ("cycle arithmetic, plain floats", t_py, "us", ""),
        ("cycle arithmetic, numpy", t_np, "us", ""),
        ("numpy / plain floats", t_np / t_py, "x", "same run"),
    ]
    report("allegro", figures, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
