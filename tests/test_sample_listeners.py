"""Sample listeners on the leader, XELA and camera threads, and the simulated rig's time-indexed ground truth.

Listeners are how the tick process gets every sample as it arrives: each must see exactly the samples
latest() shows, in order, and a broken listener must never stop a driver thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from tasa_data.drivers.dynamixel.driver import DynamixelLeader, DynamixelLeaderConfig, LeaderSample
from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain
from tasa_data.drivers.xela.driver import TactileSample, XelaConfig, XelaStream
from tasa_data.drivers.xela.fake import FakeXelaServer
from tasa_data.hand import DEFAULT_PROFILE
from tasa_data.recorders.camera import CameraConfig, CameraFrame, FakeCamera, OpenCVCameraAdapter
from tasa_data.sim.rig import SimRig

P = DEFAULT_PROFILE
TIMEOUT_S = 15.0  # generous: the test machine is shared and loaded
SMALL = CameraConfig(width=64, height=48)


def wait_for(cond: Callable[[], object], timeout: float = TIMEOUT_S, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class Recorder:
    """A listener that keeps what it was given and the thread it ran on."""

    def __init__(self, log: list | None = None, tag: str = "") -> None:
        self.items: list = []
        self.threads: set[str] = set()
        self.log, self.tag = log, tag

    def __call__(self, item) -> None:
        self.items.append(item)
        self.threads.add(threading.current_thread().name)
        if self.log is not None:
            self.log.append(self.tag)


class Raiser:
    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, item) -> None:
        self.calls += 1
        raise ValueError("shared memory segment is gone")


def count_listener_warnings(caplog: pytest.LogCaptureFixture) -> int:
    return sum(1 for r in caplog.records if r.levelno == logging.WARNING and "listener" in r.getMessage())


# ----- the three drivers behind one small interface, so each behaviour is tested on all of them -----
class Leader:
    name = "leader"
    thread = "leader-reader"

    def __init__(self) -> None:
        ids = tuple(range(1, P.n_joints + 1))
        self.chain = FakeDynamixelChain(ids)
        # A moving leader, so consecutive samples differ in value as well as in seq.
        self.chain.set_position_source(lambda t: [int(t * 1000) % 4096 + i for i in range(len(ids))])
        cfg = DynamixelLeaderConfig(port="fake-u2d2", baudrate=4_000_000, ids=ids, latency_timer_ms=1.0, read_hz=200)
        self.dev = DynamixelLeader(cfg, serial=self.chain.serial())

    def start(self) -> None:
        self.dev.connect()

    def stop(self) -> None:
        self.dev.disconnect()

    def add(self, fn) -> None:
        self.dev.add_sample_listener(fn)

    def remove(self, fn) -> None:
        self.dev.remove_sample_listener(fn)

    @staticmethod
    def key(s: LeaderSample) -> int:
        return s.seq

    @staticmethod
    def same(a: LeaderSample, b: LeaderSample) -> bool:
        return a is b  # the leader publishes the very object latest() returns


class Xela:
    name = "xela"
    thread = "xela-client"

    def __init__(self) -> None:
        tips, taxels, axes = P.tactile_shape
        base = np.arange(tips * taxels * axes, dtype=np.float64).reshape(P.tactile_shape) + 20000
        self.server = FakeXelaServer(layout="per_tip", rate_hz=100, source=lambda t: base + int(t * 100) % 50)
        self.server.start()  # its port is chosen here; stop() stops it
        cfg = XelaConfig(url=self.server.url, connect_timeout_s=TIMEOUT_S, reconnect_min_s=0.05, reconnect_max_s=0.2)
        self.dev = XelaStream(cfg, P)

    def start(self) -> None:
        self.dev.connect(wait=False)

    def stop(self) -> None:
        self.dev.disconnect()
        self.server.stop()

    def add(self, fn) -> None:
        self.dev.add_sample_listener(fn)

    def remove(self, fn) -> None:
        self.dev.remove_sample_listener(fn)

    @staticmethod
    def key(s: TactileSample) -> int:
        return s.counter

    @staticmethod
    def same(a: TactileSample, b: TactileSample) -> bool:
        # latest() builds a fresh sample per call: the same frame means equal fields.
        return (
            a.counter == b.counter
            and a.timestamp_ns == b.timestamp_ns
            and a.baseline_applied == b.baseline_applied
            and np.array_equal(a.raw, b.raw)
            and np.array_equal(a.values, b.values)
        )


class _StubLerobotCamera:
    """lerobot's OpenCVCamera at the adapter's seam: a frame every few ms."""

    def connect(self, warmup: bool = True) -> None:
        self.n = 0

    def async_read(self, timeout_ms: float = 200) -> np.ndarray:
        time.sleep(0.005)
        self.n += 1
        return np.full((SMALL.height, SMALL.width, 3), self.n % 256, dtype=np.uint8)

    def disconnect(self) -> None:
        pass


class Camera:
    def __init__(self, real: bool) -> None:
        self.name = "opencv-camera" if real else "fake-camera"
        self.thread = "camera-reader" if real else "camera-fake"
        self.dev = OpenCVCameraAdapter(SMALL, camera=_StubLerobotCamera()) if real else FakeCamera(SMALL)

    def start(self) -> None:
        self.dev.connect()

    def stop(self) -> None:
        self.dev.disconnect()

    def add(self, fn) -> None:
        self.dev.add_frame_listener(fn)

    def remove(self, fn) -> None:
        self.dev.remove_frame_listener(fn)

    @staticmethod
    def key(f: CameraFrame) -> int:
        return f.index

    @staticmethod
    def same(a: CameraFrame, b: CameraFrame) -> bool:
        return a is b


DRIVERS = {"leader": Leader, "xela": Xela, "fake-camera": lambda: Camera(False), "opencv-camera": lambda: Camera(True)}


@pytest.fixture(params=list(DRIVERS))
def driver(request) -> Iterator:
    d = DRIVERS[request.param]()
    yield d
    d.stop()


def latest_key(d) -> int | None:
    s = d.dev.latest()
    return None if s is None else d.key(s)


def test_listener_sees_every_sample_latest_shows_in_order_on_the_driver_thread(driver):
    rec = Recorder()
    driver.add(rec)  # before connect: nothing may be missed
    driver.start()
    wait_for(lambda: len(rec.items) >= 10, what=f"10 {driver.name} samples")
    driver.stop()  # the thread has stopped: latest() is now the last sample stored
    keys = [driver.key(s) for s in rec.items]
    assert keys == sorted(set(keys)), "samples out of order or repeated"
    assert all(b.timestamp_ns >= a.timestamp_ns for a, b in zip(rec.items, rec.items[1:]))
    assert driver.same(rec.items[-1], driver.dev.latest())
    assert rec.threads == {driver.thread}
    if driver.name != "xela":  # the server's counter may skip a frame the client never saw; these never skip
        assert keys == list(range(keys[0], keys[0] + len(keys)))
    assert driver.dev.health()["listener_errors"] == 0 and driver.dev.health()["listener_error"] is None


def test_listeners_run_in_the_order_added_and_remove_stops_one(driver):
    order: list[str] = []
    a, b = Recorder(order, "a"), Recorder(order, "b")
    driver.add(a)
    driver.add(b)
    driver.start()
    wait_for(lambda: len(b.items) >= 3, what="3 samples")
    driver.remove(a)
    driver.remove(a)  # removing twice (or something never added) is harmless
    driver.remove(Recorder())
    n_a = len(a.items)
    wait_for(lambda: len(b.items) >= n_a + 5, what="5 samples after remove")
    driver.stop()
    k = len(a.items)
    assert k <= n_a + 1  # at most the sample in flight while remove() ran
    assert order[: 2 * k] == ["a", "b"] * k and set(order[2 * k :]) == {"b"}
    assert all(x is y for x, y in zip(a.items, b.items[:k], strict=True))  # both got the same sample object


def test_a_raising_listener_is_counted_logged_once_and_never_stops_the_stream(driver, caplog):
    # On the package logger too: a CLI test run earlier in this process may have left it at --log-level=ERROR.
    caplog.set_level(logging.WARNING, logger="tasa_data")
    bad, good = Raiser(), Recorder()
    driver.add(bad)
    driver.add(good)  # after the raiser: still called for every sample
    driver.start()
    wait_for(lambda: bad.calls >= 5, what="5 failing listener calls")
    first = latest_key(driver)
    wait_for(lambda: latest_key(driver) > first, what="latest() to keep advancing")
    health = driver.dev.health()
    assert health["listener_errors"] >= 5 and isinstance(health["listener_errors"], int)
    assert "ValueError" in health["listener_error"] and "shared memory segment is gone" in health["listener_error"]
    assert len(good.items) >= bad.calls - 1  # the next listener ran despite the raise
    driver.remove(bad)
    removed_at = bad.calls
    wait_for(lambda: len(good.items) >= bad.calls + 3, what="samples after removing the raiser")
    driver.stop()
    assert removed_at <= bad.calls <= removed_at + 1  # at most the sample in flight while remove() ran
    assert driver.dev.health()["listener_errors"] == bad.calls
    assert count_listener_warnings(caplog) == 1


def test_leader_listeners_survive_disconnect_and_connect():
    d = Leader()
    try:
        rec = Recorder()
        d.add(rec)
        d.start()
        wait_for(lambda: len(rec.items) >= 3, what="3 leader samples")
        d.stop()
        n = len(rec.items)
        d.start()
        wait_for(lambda: len(rec.items) >= n + 3, what="3 leader samples after reconnect")
    finally:
        d.stop()
    assert [s.seq for s in rec.items[n:]][:3] == [1, 2, 3]  # seq restarts per connection, the listener stays
    assert d.dev.latest() is rec.items[-1]


def test_xela_listener_gets_baseline_subtracted_samples_like_latest():
    d = Xela()
    try:
        rec = Recorder()
        d.start()
        wait_for(lambda: d.dev.latest() is not None, what="a XELA frame")
        baseline = np.full(P.tactile_shape, 100.0, dtype=np.float32)
        d.dev.set_baseline(baseline)
        d.add(rec)
        wait_for(lambda: len(rec.items) >= 3, what="3 XELA samples")
    finally:
        d.stop()
    for s in rec.items:
        assert s.baseline_applied and s.values.shape == P.tactile_shape
        np.testing.assert_array_equal(s.values, s.raw - baseline)
    assert Xela.same(rec.items[-1], d.dev.latest())


# ----- the simulated rig's ground truth at a past instant -----
def _same_gt(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_ground_truth_at_returns_the_entry_current_at_each_time_and_nothing_from_before_a_reset():
    rig = SimRig(seed=5, can_link=False)
    try:
        # Before start: the one entry made at construction.
        gt0 = rig.ground_truth()
        t0 = gt0["timestamp_ns"]
        assert rig.ground_truth_at(t0 - 1) is None
        assert _same_gt(rig.ground_truth_at(t0), gt0)
        assert _same_gt(rig.ground_truth_at(time.monotonic_ns() + 10**9), gt0)

        rig.start()
        seen: dict[int, dict] = {}
        deadline = time.monotonic() + TIMEOUT_S
        while len(seen) < 8 and time.monotonic() < deadline:
            gt = rig.ground_truth()
            seen[gt["timestamp_ns"]] = gt
            time.sleep(0.01)
        assert len(seen) >= 8, "the world loop produced too few ground-truth entries"
        stamps = sorted(seen)
        for ts in stamps:
            at = rig.ground_truth_at(ts)
            assert at["timestamp_ns"] == ts and _same_gt(at, seen[ts])
            before = rig.ground_truth_at(ts - 1)
            assert before is not None and before["timestamp_ns"] < ts
        # Between two observed entries: the newest at or before t, never a later one.
        mid = (stamps[-2] + stamps[-1]) // 2
        assert stamps[-2] <= rig.ground_truth_at(mid)["timestamp_ns"] <= mid

        t_reset = time.monotonic_ns()
        rig.reset_episode()
        assert rig.ground_truth_at(t_reset) is None  # the old episode's history is gone
        wait_for(lambda: rig.ground_truth()["timestamp_ns"] > t_reset + 10**7, what="ground truth after the reset")
        early = rig.ground_truth_at(t_reset + 1)
        assert early is None or early["timestamp_ns"] > t_reset
        for t in (time.monotonic_ns(), time.monotonic_ns() + 10**9):
            at = rig.ground_truth_at(t)
            assert t_reset < at["timestamp_ns"] <= t
    finally:
        rig.stop()
    # Stopped: nothing new arrives, so a future time gives exactly what ground_truth() gives.
    assert _same_gt(rig.ground_truth_at(time.monotonic_ns() + 10**9), rig.ground_truth())
