"""The 10 Hz synchronizer, the teleop loop and the episode buffer, with stand-in streams (no devices)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from tasa_data.hand import DEFAULT_PROFILE, TIMING_STREAMS, timing_key
from tasa_data.recorders.episode import EpisodeBuffer
from tasa_data.recorders.sync import StreamSource, Synchronizer, Tick, relative_sleep_run
from tasa_data.recorders.teleop import TeleopLoop


class FreshStream:
    """A stream whose latest sample is always a few microseconds old, until frozen or broken."""

    def __init__(self, name: str, size: int, max_age_s: float = 0.05) -> None:
        self.name, self.size, self.max_age_s = name, size, max_age_s
        self.frozen_at: int | None = None
        self.err: BaseException | None = None
        self.reads = 0

    def read(self):
        self.reads += 1
        ts = self.frozen_at if self.frozen_at is not None else time.monotonic_ns()
        return StreamSource(self.name, lambda: (np.full(self.size, self.reads, np.float32), ts), 1).read()

    def error(self):
        return self.err


def streams():
    p = DEFAULT_PROFILE
    return [
        FreshStream("follower", p.n_joints),
        FreshStream("tactile", p.n_tactile),
        FreshStream("action", p.n_joints),
        FreshStream("leader", p.n_joints),
    ]


def test_n_ticks_on_absolute_deadlines():
    ticks: list[Tick] = []
    sync = Synchronizer(streams(), fps=50, on_tick=ticks.append)
    sync.start(25)
    assert sync.wait(30)
    assert sync.fault is None and len(ticks) == 25 and sync.stats.ticks == 25
    period = 1_000_000_000 // 50
    assert [t.tick_ns - ticks[0].tick_ns for t in ticks] == [k * period for k in range(25)]
    assert all(t.taken_ns >= t.tick_ns for t in ticks)
    assert set(ticks[0].values) == {"follower", "tactile", "action", "leader"}
    assert threading.current_thread().name != sync._thread.name == "tick-50hz"


def test_a_slow_tick_is_caught_up_not_dropped():
    """One callback taking 2.5 periods: every deadline still gets its frame, the late ones are counted."""
    ticks: list[Tick] = []

    def on_tick(t: Tick) -> None:
        ticks.append(t)
        if t.index == 3:
            time.sleep(0.05)  # 2.5 periods at 50 Hz

    sync = Synchronizer(streams(), fps=50, on_tick=on_tick, fault_after_s=5.0)
    sync.run(20)
    assert len(ticks) == 20
    assert sync.stats.missed_ticks >= 1 and sync.stats.late_ticks >= 2
    assert ticks[-1].tick_ns - ticks[0].tick_ns == 19 * 20_000_000


def test_relative_sleep_pacing_loses_frames_when_iterations_are_slow():
    """lerobot-record's pacing: a slow iteration is never made up, so frames fall below fps x duration."""
    n = {"i": 0}

    def work():
        n["i"] += 1
        if n["i"] % 3 == 0:
            time.sleep(0.03)  # 1.5 periods at 50 Hz

    stats = relative_sleep_run(streams(), fps=50, duration_s=0.6, work=work)
    assert stats.ticks < 0.6 * 50 - 3


def test_stale_samples_are_counted_and_a_long_stall_faults_naming_the_stream():
    ss = streams()
    tactile = ss[1]
    ticks: list[Tick] = []

    def on_tick(t: Tick) -> None:
        ticks.append(t)
        if t.index == 5:
            tactile.frozen_at = time.monotonic_ns()

    sync = Synchronizer(ss, fps=50, on_tick=on_tick, fault_after_s=0.2)
    sync.run(200)
    assert sync.fault is not None and "tactile stream stale" in sync.fault
    assert sync.stats.stale["tactile"] >= 5 and sync.stats.stale["follower"] == 0
    assert 5 < len(ticks) < 40  # stopped about 0.25 s after the stall, not at the end
    assert "tactile" in ticks[-1].stale


def test_a_driver_error_stops_the_run_with_its_message():
    ss = streams()
    sync = Synchronizer(ss, fps=50, on_tick=lambda t: setattr(ss[0], "err", RuntimeError("watchdog tripped")))
    sync.run(50)
    assert sync.fault == "follower stream failed: watchdog tripped"
    assert sync.stats.ticks == 1


def test_a_stream_with_no_sample_faults_at_once():
    ss = streams()
    ss[3].read = lambda: None
    sync = Synchronizer(ss, fps=50)
    sync.run(10)
    assert sync.fault is not None and "leader" in sync.fault and sync.stats.ticks == 0


def test_stop_ends_the_run_early():
    sync = Synchronizer(streams(), fps=50)
    sync.start(None)
    time.sleep(0.1)
    sync.stop("operator")
    assert sync.wait(10)
    assert sync.stop_reason == "operator" and sync.fault is None and sync.stats.ticks >= 1


def test_episode_buffer_gives_the_dataset_contract():
    buf = EpisodeBuffer(DEFAULT_PROFILE, capacity=2)
    sync = Synchronizer(streams(), fps=50, on_tick=lambda t: buf.append(t, {"contact": np.array([True, False])}))
    sync.run(5)
    frames = buf.frames("task text")
    spec = DEFAULT_PROFILE.feature_spec()
    assert set(frames) == set(spec) | {"task"}
    for key, ft in spec.items():
        assert frames[key].shape == (5, *ft["shape"]) and frames[key].dtype == ft["dtype"]
    ticks = frames[timing_key("tick")][:, 0]
    assert np.all(np.diff(ticks) == 20_000_000)
    for s in TIMING_STREAMS[1:]:
        assert np.all(frames[timing_key(s)][:, 0] > 0)
    assert buf.ground_truth()["contact"].shape == (5, 2)


class StandInLeader:
    def __init__(self) -> None:
        self.q = np.zeros(DEFAULT_PROFILE.n_joints)
        self.ts = time.monotonic_ns()

    def follower_targets(self):
        return self.q, self.ts

    def move(self, value: float) -> None:
        self.q = np.full(DEFAULT_PROFILE.n_joints, value)
        self.ts = time.monotonic_ns()


class StandInHand:
    def __init__(self) -> None:
        self.targets: list[np.ndarray] = []

    def set_targets(self, q) -> None:
        self.targets.append(np.asarray(q))


def _poll(cond, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return False


def test_teleop_forwards_new_leader_samples_and_holds_when_stale_or_told():
    leader, hand = StandInLeader(), StandInHand()
    with TeleopLoop(leader, hand, stale_after_s=0.2) as tl:
        assert tl._thread.name == "teleop"
        leader.move(0.1)
        assert _poll(lambda: hand.targets and hand.targets[-1][0] == pytest.approx(0.1))
        n = len(hand.targets)
        time.sleep(0.05)
        assert len(hand.targets) == n  # the same sample is not re-sent
        tl.hold("xela fault")
        leader.move(0.2)
        time.sleep(0.05)
        assert hand.targets[-1][0] == pytest.approx(0.1) and tl.holding == "xela fault"
        tl.release()
        leader.move(0.3)
        assert _poll(lambda: hand.targets[-1][0] == pytest.approx(0.3))
        # A sample already older than the staleness bound is not forwarded: the hand holds.
        leader.q = np.full(DEFAULT_PROFILE.n_joints, 0.4)
        leader.ts = time.monotonic_ns() - 1_000_000_000
        assert _poll(lambda: tl.stale_polls > 0)
        assert hand.targets[-1][0] == pytest.approx(0.3)


def test_keyboard_control_reads_single_keys_from_a_terminal_stream():
    import os

    from tasa_data.recorders.control import DISCARD, QUIT, START, STOP, KeyboardControl

    r, w = os.pipe()
    with os.fdopen(r, "rb", buffering=0) as stream:
        messages: list[str] = []
        kb = KeyboardControl(stream=stream, printer=messages.append).start()
        try:
            os.write(w, b"x ")  # unknown keys are ignored
            assert kb.wait_start(0, 3) == START
            os.write(w, b"s")
            assert _poll(lambda: kb._keys.qsize() > 0)
            assert kb.poll() == STOP
            os.write(w, b"d")
            assert _poll(lambda: kb._keys.qsize() > 0)
            assert kb.poll() == DISCARD
            os.write(w, b"n")
            assert kb.ask_outcome(0, "success") == "failure"
            os.write(w, b"q")
            assert kb.wait_start(1, 3) == QUIT
        finally:
            kb.close()
            os.close(w)
        assert any("space" in m for m in messages) and kb._thread.name == "keyboard"
