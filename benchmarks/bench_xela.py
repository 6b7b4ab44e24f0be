"""XELA stream benchmark: frames parsed per second (pure parser) and the client's CPU share at 100 Hz.

Parsing: `parse_frame` on a two-sensor frame (one sensor per fingertip) and on the single-sensor
368-taxel Allegro frame, both written by the fake server as 1.8 frames (data, integer, temp), one
thread, timed in thread CPU seconds (so a loaded machine does not count against it). Goal: at least
20x the stream rate.

Client CPU: the fake server runs in a child process (so its CPU is not counted); this process runs
only `XelaStream`. The share is this process's CPU time over wall time while the fake streams at
100 Hz: it covers the `xela-client` thread and websockets' socket-reader thread (the main thread
sleeps). The `xela-client` thread's own CPU time is shown as well. Goal: under 5 % of one core.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import parse_args, report

from tasa_data.drivers.xela.driver import XelaConfig, XelaStream
from tasa_data.drivers.xela.fake import FakeXelaServer
from tasa_data.drivers.xela.protocol import parse_frame
from tasa_data.drivers.xela.taxel_map import resolve_fingertip_map
from tasa_data.hand import DEFAULT_PROFILE

STREAM_HZ = 100.0
LAYOUT_NAMES = {"per_tip": "two-sensor", "allegro_set": "368-taxel"}

_SERVER_CHILD = """
import sys
from tasa_data.drivers.xela.fake import FakeXelaServer
with FakeXelaServer(layout=sys.argv[1], rate_hz=float(sys.argv[2])) as srv:
    print(srv.url, flush=True)
    sys.stdin.read()  # runs until the parent closes our stdin
"""


def parse_rate(layout: str, seconds: float) -> tuple[float, float, int]:
    """(frames parsed per second, json.loads alone per second, frame size in bytes)."""
    text = FakeXelaServer(layout=layout).build_frame(12345, time.monotonic())
    fmap = resolve_fingertip_map(layout, DEFAULT_PROFILE)
    rates = []
    for fn in (lambda: parse_frame(text, fmap, DEFAULT_PROFILE), lambda: json.loads(text)):
        # Thread CPU time, not wall time: "on one core" even when the machine is shared and loaded.
        n, t0 = 0, time.thread_time()
        while (elapsed := time.thread_time() - t0) < seconds:
            for _ in range(50):
                fn()
            n += 50
        rates.append(n / elapsed)
    return rates[0], rates[1], len(text)


def client_cpu(layout: str, seconds: float) -> tuple[float, float, float, int]:
    """(process CPU share, xela-client thread CPU share, measured rate_hz, dropped) against a child server."""
    child = subprocess.Popen(
        [sys.executable, "-c", _SERVER_CHILD, layout, str(STREAM_HZ)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        url = child.stdout.readline().strip()
        stream = XelaStream(XelaConfig(url=url, fingertip_map=layout, connect_timeout_s=20), DEFAULT_PROFILE)
        with stream:
            time.sleep(0.5)  # past connection set-up
            client = next(t for t in threading.enumerate() if t.name == "xela-client")
            clock = time.pthread_getcpuclockid(client.ident)
            f0 = stream.health()["frames_received"]
            w0, p0, c0 = time.perf_counter(), time.process_time(), time.clock_gettime(clock)
            time.sleep(seconds)
            wall = time.perf_counter() - w0
            proc, thread = time.process_time() - p0, time.clock_gettime(clock) - c0
            h = stream.health()
            rate = (h["frames_received"] - f0) / wall
        return proc / wall, thread / wall, rate, h["dropped"]
    finally:
        child.stdin.close()
        child.wait(timeout=20)


def main() -> int:
    args = parse_args(__doc__.splitlines()[0])
    parse_s = 0.5 if args.quick else 2.0
    cpu_s = 2.0 if args.quick else 10.0
    figures: list[tuple[str, float | int | str, str, str]] = []
    goal_parse = f">= {20 * STREAM_HZ:.0f}/s (20x {STREAM_HZ:.0f} Hz)"
    for layout, name in LAYOUT_NAMES.items():
        rate, json_rate, size = parse_rate(layout, parse_s)
        figures.append((f"parse {name} frame ({size} B)", rate, "frames/s", goal_parse))
        figures.append((f"  json.loads alone, {name}", json_rate, "frames/s", "reference"))
        figures.append((f"  parse rate / stream rate, {name}", rate / STREAM_HZ, "x", ">= 20"))
    for layout, name in LAYOUT_NAMES.items():
        proc, thread, rate, dropped = client_cpu(layout, cpu_s)
        figures.append((f"client CPU at {STREAM_HZ:.0f} Hz, {name} (process)", 100 * proc, "% core", "< 5 %"))
        figures.append((f"  xela-client thread alone, {name}", 100 * thread, "% core", ""))
        figures.append((f"  frames received, {name}", rate, "Hz", f"~{STREAM_HZ:.0f}"))
        figures.append((f"  dropped frames, {name}", dropped, "frames", "0"))
    report("xela", figures, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
