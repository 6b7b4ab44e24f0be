"""Allegro PD loop against the simulated hand: cycles/s and latency from 4th position frame to 4th torque frame.

Latency is the driver's own figure: `time.monotonic_ns()` in the `allegro-pd` thread right after `bus.recv()`
returned the 4th finger frame, to right after the 4th SET_TORQUE `bus.send()` returned. The delay before that
(the bus's receive timestamp `msg.timestamp` to the reader waking) is reported separately as rx delay.
The simulated hand runs in the same process (a python-can virtual bus), so it competes for the GIL too.

Phases, each with a fresh hand and driver on its own channel:
  idle          no load
  loaded        a thread runs a numpy busy loop (small arrays: Python-bound, holds the GIL, as the recorder)
  loaded_gil5ms the same with Python's default 5 ms GIL switch interval (gil_switch_interval_s=None)
                instead of the driver's default 0.1 ms
  external      loaded, but the simulated hand runs in its own process behind a Unix datagram socket (a small
                `can.BusABC` below), as a real hand sits behind the kernel: only the PD thread and the load
                share the driver's GIL. This is the figure to hold against the 333 Hz / p99 < 1 ms goal.
and a micro-benchmark of one cycle's arithmetic, plain Python floats vs numpy on 16 values.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import socket
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import parse_args, report

from tasa_data.drivers.allegro import AllegroConfig, AllegroHand
from tasa_data.drivers.fake.allegro import SimulatedAllegro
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


class _DatagramBus(can.BusABC):
    """A point-to-point CAN link over a connected Unix datagram socket (benchmark only)."""

    _FRAME = struct.Struct("<IBB8sd")  # id, flags, dlc, data, sender's time.time()

    def __init__(self, sock: socket.socket, **kwargs: object) -> None:
        super().__init__(channel="datagram", **kwargs)
        self._sock = sock

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        flags = int(msg.is_remote_frame) | int(msg.is_error_frame) << 1
        self._sock.send(self._FRAME.pack(msg.arbitration_id, flags, msg.dlc, bytes(msg.data), time.time()))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._sock.settimeout(timeout)
        try:
            raw = self._sock.recv(self._FRAME.size)
        except (TimeoutError, BlockingIOError):  # timeout 0 makes the socket non-blocking
            return None, False
        aid, flags, dlc, data, ts = self._FRAME.unpack(raw)
        remote, error = bool(flags & 1), bool(flags & 2)
        msg = can.Message(
            timestamp=ts,
            arbitration_id=aid,
            is_extended_id=False,
            is_remote_frame=remote,
            is_error_frame=error,
            dlc=dlc,
            data=None if remote else data[:dlc],
        )
        return msg, False

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()


def _datagram_socket(own: str, peer: str | None) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(own)
    if peer is not None:
        sock.connect(peer)
    return sock


def _external_hand(own: str, peer: str, ready, stop) -> None:
    """Child process: a SimulatedAllegro behind the datagram socket until `stop` is set."""
    bus = _DatagramBus(_datagram_socket(own, peer))
    with SimulatedAllegro("datagram", bus=bus):
        ready.set()
        stop.wait()
    bus.shutdown()


def _phase(name: str, seconds: float, load: bool, gil: float | None, external: bool = False) -> dict:
    channel = f"bench-allegro-{name}-{time.monotonic_ns()}"
    stop = threading.Event()
    loops = [0]
    loader = threading.Thread(target=_cpu_load, args=(stop, loops), name="bench-cpu-load", daemon=True)
    cfg = AllegroConfig(
        interface="virtual", channel=channel, watchdog_s=1.0, stale_target_s=3600.0, gil_switch_interval_s=gil
    )
    with contextlib.ExitStack() as stack:
        if external:
            tmp = stack.enter_context(tempfile.TemporaryDirectory())
            mine, theirs = f"{tmp}/driver.sock", f"{tmp}/hand.sock"
            sock = _datagram_socket(mine, None)
            bus = _DatagramBus(sock)
            stack.callback(bus.shutdown)  # last: after the child has stopped sending
            ctx = mp.get_context("spawn")
            ready, child_stop = ctx.Event(), ctx.Event()
            child = ctx.Process(target=_external_hand, args=(theirs, mine, ready, child_stop), daemon=True)
            child.start()
            stack.callback(child.join, 5.0)
            stack.callback(child_stop.set)
            if not ready.wait(30.0):
                raise RuntimeError("the external simulated hand did not start")
            sock.connect(theirs)
            sim = None
        else:
            sim = stack.enter_context(SimulatedAllegro(channel))
            bus = None
        hand = stack.enter_context(AllegroHand(cfg, bus=bus))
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
        stats = sim.stream_stats() if sim is not None else {"late_periods": -1, "rate_hz": float("nan")}
        stop.set()
        if load:
            loader.join()
    return {
        "cycles_per_s": (h["cycles"] - c0) / elapsed,
        "p50": h["latency_us_p50"],
        "p99": h["latency_us_p99"],
        "max": h["latency_us_max"],
        "rx_p99": h["rx_delay_us_p99"],
        "sim_late": stats["late_periods"],
        "sim_rate": stats["rate_hz"],
        "incomplete": h["incomplete_cycles"],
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
    ext = _phase("external", seconds, load=True, gil=GIL, external=True)
    t_py, t_np = _micro(2_000 if args.quick else 20_000)
    goal_lat = "goal p99 < 1000 us"
    figures = [
        ("cycles/s (loaded, external hand)", ext["cycles_per_s"], "Hz", "goal 333 sustained"),
        ("latency p50 (loaded, external hand)", ext["p50"], "us", ""),
        ("latency p99 (loaded, external hand)", ext["p99"], "us", goal_lat),
        ("latency max (loaded, external hand)", ext["max"], "us", ""),
        ("rx delay p99 (loaded, external hand)", ext["rx_p99"], "us", "send -> reader"),
        ("incomplete cycles (loaded, external hand)", ext["incomplete"], "cycles", "0"),
        ("cycles/s (loaded, GIL 0.1 ms)", loaded["cycles_per_s"], "Hz", "in-process sim"),
        ("latency p50 (loaded, GIL 0.1 ms)", loaded["p50"], "us", ""),
        ("latency p99 (loaded, GIL 0.1 ms)", loaded["p99"], "us", goal_lat),
        ("latency max (loaded, GIL 0.1 ms)", loaded["max"], "us", ""),
        ("rx delay p99 (loaded, GIL 0.1 ms)", loaded["rx_p99"], "us", "bus timestamp -> reader"),
        ("sim late periods (loaded, GIL 0.1 ms)", loaded["sim_late"], "periods", "of the simulated hand"),
        ("incomplete cycles (loaded, GIL 0.1 ms)", loaded["incomplete"], "cycles", "0"),
        ("cycles/s (idle)", idle["cycles_per_s"], "Hz", ""),
        ("latency p50 (idle)", idle["p50"], "us", ""),
        ("latency p99 (idle)", idle["p99"], "us", ""),
        ("cycles/s (loaded, GIL 5 ms default)", loaded5["cycles_per_s"], "Hz", ""),
        ("latency p99 (loaded, GIL 5 ms default)", loaded5["p99"], "us", ""),
        ("rx delay p99 (loaded, GIL 5 ms default)", loaded5["rx_p99"], "us", ""),
        ("p99 ratio GIL 5 ms / 0.1 ms", loaded5["p99"] / max(loaded["p99"], 1e-9), "x", "same run"),
        ("cycle arithmetic, plain floats", t_py, "us", ""),
        ("cycle arithmetic, numpy", t_np, "us", ""),
        ("numpy / plain floats", t_np / t_py, "x", "same run"),
    ]
    report("allegro", figures, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
