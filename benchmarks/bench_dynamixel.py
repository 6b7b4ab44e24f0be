"""Dynamixel leader against the fake chain: reads/s, the driver's CPU per read next to a bare GroupSyncRead loop's.

Host overhead (fake answering at once, no wire time): a bare dynamixel-sdk loop (stock PortHandler with the
fake serial as its `ser`, GroupSyncRead of Present Position, getData per ID) and the driver's `read_once()`
(the same SDK calls plus decoding, unwrapping, the immutable sample and its counters) run in alternating
rounds in this thread; CPU per read is `time.thread_time()`, which includes the fake's own work (measured
alone and also taken out of both for a host-only ratio). Goal: the driver adds at most 50 % over the bare
loop. Then the `leader-reader` thread's own figures (reads/s, CPU per read from its thread clock) with the
instant fake, and reads/s with realistic wire time at 4 Mbit/s and 1 Mbit/s (return delay 0, as the driver
sets it); and how long an unplugged U2D2 and a silent servo take to be reported.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import parse_args, report
from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, PacketHandler, PortHandler

from tasa_data.drivers.dynamixel import protocol as dxp
from tasa_data.drivers.dynamixel.driver import DynamixelLeader, DynamixelLeaderConfig
from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain
from tasa_data.hand import DEFAULT_PROFILE

IDS = tuple(range(1, DEFAULT_PROFILE.n_joints + 1))


def _chain(realtime: bool) -> FakeDynamixelChain:
    chain = FakeDynamixelChain(IDS, realtime=realtime)
    chain.set_positions([1000 * k - 3000 for k in range(len(IDS))])
    return chain


def bare_round(n: int) -> float:
    """CPU seconds per read of a bare SDK loop against an instant fake."""
    chain = _chain(realtime=False)
    port = PortHandler("fake")
    port.ser = chain.serial()
    port.is_open = True
    port.baudrate = 4_000_000
    port.tx_time_per_byte = 10_000.0 / port.baudrate
    ph = PacketHandler(2.0)
    gsr = GroupSyncRead(port, ph, dxp.ADDR_PRESENT_POSITION, dxp.LEN_PRESENT_POSITION)
    for i in IDS:
        gsr.addParam(i)
    c0 = time.thread_time()
    for _ in range(n):
        if gsr.txRxPacket() != COMM_SUCCESS:
            raise RuntimeError("bare sync read failed")
        _ = [gsr.getData(i, dxp.ADDR_PRESENT_POSITION, dxp.LEN_PRESENT_POSITION) for i in IDS]
    return (time.thread_time() - c0) / n


def fake_round(n: int) -> float:
    """CPU seconds per read spent by the fake chain itself (request in, replies out), included in both loops."""
    chain = _chain(realtime=False)
    ser = chain.serial()
    request = dxp.sync_read_request(dxp.ADDR_PRESENT_POSITION, dxp.LEN_PRESENT_POSITION, IDS)
    reply_len = len(IDS) * (11 + dxp.LEN_PRESENT_POSITION)
    c0 = time.thread_time()
    for _ in range(n):
        ser.reset_input_buffer()
        ser.write(request)
        if len(ser.read(reply_len)) != reply_len:
            raise RuntimeError("fake did not answer")
    return (time.thread_time() - c0) / n


def _leader(chain: FakeDynamixelChain, **kw) -> DynamixelLeader:
    cfg = DynamixelLeaderConfig(port="fake", baudrate=kw.pop("baudrate", 4_000_000), ids=IDS, **kw)
    return DynamixelLeader(cfg, serial=chain.serial())


def driver_round(n: int) -> float:
    """CPU seconds per read of the driver's read_once() against an instant fake."""
    leader = _leader(_chain(realtime=False), read_hz=0, latency_timer_ms=1.0)
    leader.connect(start_reader=False)
    try:
        c0 = time.thread_time()
        for _ in range(n):
            if leader.read_once() is None:
                raise RuntimeError("driver sync read failed")
        return (time.thread_time() - c0) / n
    finally:
        leader.disconnect()


def reader_thread(realtime: bool, seconds: float, baudrate: int = 4_000_000) -> tuple[float, float]:
    """(reads/s, reader CPU s per read) of the leader-reader thread at read_hz=0."""
    leader = _leader(_chain(realtime), read_hz=0, latency_timer_ms=1.0, baudrate=baudrate)
    with leader:
        time.sleep(0.2)
        h0, t0 = leader.health(), time.monotonic()
        time.sleep(seconds)
        h1, t1 = leader.health(), time.monotonic()
    reads = h1["reads"] - h0["reads"]
    return reads / (t1 - t0), (h1["reader_cpu_s"] - h0["reader_cpu_s"]) / max(reads, 1)


def detection_s(fault: str) -> float:
    """Seconds from a fault to the reader's typed error (read_hz 200, latency timer 1 ms)."""
    chain = _chain(realtime=True)
    leader = _leader(chain, read_hz=200, latency_timer_ms=1.0)
    with leader:
        while leader.latest() is None:
            time.sleep(0.001)
        t0 = time.monotonic()
        if fault == "unplug":
            chain.disconnect()
        else:
            chain.missing_ids = {IDS[-1]}
        while leader.error() is None and time.monotonic() - t0 < 10:
            time.sleep(0.0005)
        return time.monotonic() - t0


def main() -> int:
    args = parse_args(__doc__.splitlines()[0])
    n, rounds, seconds = (300, 3, 0.5) if args.quick else (2000, 7, 2.0)
    bare, drv, fake = [], [], []
    for _ in range(rounds):
        bare.append(bare_round(n))
        drv.append(driver_round(n))
        fake.append(fake_round(n))
    bare_us, drv_us, fake_us = (statistics.median(x) * 1e6 for x in (bare, drv, fake))
    ratio = drv_us / bare_us
    # Host side only: take the fake's own work out of both.
    host_ratio = (drv_us - fake_us) / max(bare_us - fake_us, 1e-9)
    instant_rate, reader_cpu = reader_thread(realtime=False, seconds=seconds)
    rate_4m, _ = reader_thread(realtime=True, seconds=seconds)
    rate_1m, _ = reader_thread(realtime=True, seconds=seconds, baudrate=1_000_000)
    unplug = detection_s("unplug")
    silent = detection_s("silent")
    figures = [
        (f"bare SDK sync read CPU ({len(IDS)} servos)", bare_us, "us/read", ""),
        ("driver read_once CPU", drv_us, "us/read", ""),
        ("fake chain's own CPU (in both)", fake_us, "us/read", ""),
        ("driver / bare CPU ratio", ratio, "x", "<= 1.5"),
        ("driver / bare CPU ratio, fake's work removed", host_ratio, "x", "<= 1.5"),
        ("leader-reader reads/s, instant fake", instant_rate, "reads/s", ""),
        ("leader-reader CPU per read (thread clock)", reader_cpu * 1e6, "us/read", ""),
        ("leader-reader reads/s, 4 Mbit/s wire", rate_4m, "reads/s", ""),
        ("leader-reader reads/s, 1 Mbit/s wire", rate_1m, "reads/s", ""),
        ("unplug detected after", unplug * 1e3, "ms", "< 1000"),
        ("silent servo reported after", silent * 1e3, "ms", "< 1000"),
    ]
    report("dynamixel", figures, args.json)
    print(
        f"\ndriver adds {100 * (ratio - 1):.0f} % CPU over the bare GroupSyncRead loop, "
        f"{100 * (host_ratio - 1):.0f} % of the host-side SDK work alone (goal <= 50 %)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
