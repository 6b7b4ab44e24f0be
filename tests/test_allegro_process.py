"""The Allegro PD loop in its own process, against a simulated V4 hand on the inter-process CAN link.

Also: which driver `pd_isolation` picks, and the simulated hand's catch-up after a host stall.
"""

import glob
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import threading
import time

import can
import numpy as np
import pytest

from tasa_data.drivers.allegro import protocol as p
from tasa_data.drivers.allegro.can_link import link_pair
from tasa_data.drivers.allegro.driver import (
    AllegroBusError,
    AllegroConfig,
    AllegroConfigError,
    AllegroHand,
    AllegroWatchdogError,
    UnsupportedHardwareError,
)
from tasa_data.drivers.allegro.fake import SimulatedAllegro
from tasa_data.drivers.allegro.process import AllegroHandProcess, make_allegro_hand, resolve_isolation
from tasa_data.drivers.errors import DriverError
from tasa_data.hand import DEFAULT_PROFILE, JOINTS_PER_FINGER

N = len(DEFAULT_PROFILE.all_joint_names)
NF = N // JOINTS_PER_FINGER
SET_PERIOD_OFF = (p.wire_id(p.SET_PERIOD), p.encode_period(0, 0, 0))
SYSTEM_OFF = (p.wire_id(p.SYSTEM_OFF), b"")


def wait_for(cond, timeout=15.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def process_gone(pid: int) -> bool:
    """True once `pid` has exited (a zombie that its new parent has not reaped yet counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (FileNotFoundError, ProcessLookupError):
        return True


def shm_blocks(pid: int) -> set[str]:
    """The PD processes' shared blocks in /dev/shm made by the process `pid`."""
    return set(glob.glob(f"/dev/shm/tasa-allegro-{pid}-*"))


def summary(frames):
    return [(f.arbitration_id, f.data) for f in frames]


@pytest.fixture(scope="module")
def link_dir():
    # Unix socket paths are limited to about 100 characters: keep the directory short.
    d = tempfile.mkdtemp(prefix="tl-", dir="/tmp")
    yield d
    shutil.rmtree(d, ignore_errors=True)


_n_links = iter(range(1_000_000))


@pytest.fixture
def link(link_dir):
    d = os.path.join(link_dir, str(next(_n_links)))
    os.mkdir(d)
    return link_pair(d)


def proc_config(link, **kw) -> AllegroConfig:
    drv, hand = link
    # Generous watchdog and timeouts: the machine is loaded. No SCHED_FIFO: the test host is shared.
    kw.setdefault("watchdog_s", 0.5)
    kw.setdefault("connect_timeout_s", 5.0)
    kw.setdefault("realtime_priority", 0)
    return AllegroConfig(interface="tasa_link", channel=drv, bus_kwargs={"peer": hand}, pd_isolation="process", **kw)


def start_sim(link, **kw) -> SimulatedAllegro:
    return SimulatedAllegro(link[1], interface="tasa_link", **kw).start()


# ----------------------------------------------------------------------------------------------------------
# which driver: resolve_isolation / make_allegro_hand
# ----------------------------------------------------------------------------------------------------------


@pytest.fixture
def virtual_bus():
    bus = can.Bus(interface="virtual", channel=f"test-allegro-process-{os.getpid()}")
    yield bus
    bus.shutdown()


def test_auto_isolation_is_a_thread_for_virtual_or_a_given_bus_else_a_process(virtual_bus):
    assert resolve_isolation(AllegroConfig(interface="virtual")) == "thread"
    assert resolve_isolation(AllegroConfig(interface="socketcan"), bus=virtual_bus) == "thread"
    assert resolve_isolation(AllegroConfig(interface="socketcan")) == "process"
    assert resolve_isolation(AllegroConfig(interface="pcan", channel="PCAN_USBBUS1")) == "process"
    assert resolve_isolation(AllegroConfig(interface="tasa_link")) == "process"
    assert resolve_isolation(AllegroConfig(interface="socketcan", pd_isolation="thread")) == "thread"


def test_make_allegro_hand_builds_the_resolved_driver(virtual_bus):
    # Construction only: nothing is connected, no process started.
    threaded = make_allegro_hand(AllegroConfig(interface="virtual", channel="unused"))
    assert type(threaded) is AllegroHand
    assert threaded.health()["pd_isolation"] == "thread"
    given = make_allegro_hand(AllegroConfig(interface="socketcan"), bus=virtual_bus)
    assert type(given) is AllegroHand
    isolated = make_allegro_hand(AllegroConfig(interface="socketcan"))
    assert isinstance(isolated, AllegroHandProcess)
    h = isolated.health()
    assert h["pd_isolation"] == "process" and h["pd_pid"] is None and not h["connected"]


def test_process_isolation_with_a_bus_object_is_refused(virtual_bus):
    cfg = AllegroConfig(interface="socketcan", pd_isolation="process")
    with pytest.raises(AllegroConfigError, match="pass no bus object"):
        resolve_isolation(cfg, bus=virtual_bus)
    with pytest.raises(AllegroConfigError, match="pass no bus object"):
        make_allegro_hand(cfg, bus=virtual_bus)


def test_process_isolation_on_a_virtual_bus_is_refused():
    cfg = AllegroConfig(interface="virtual", channel="unused", pd_isolation="process")
    with pytest.raises(AllegroConfigError, match="'virtual' bus.*pd_isolation 'thread'"):
        make_allegro_hand(cfg)


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"pd_isolation": "fork"}, "pd_isolation must be one of"),
        ({"pd_isolation": ""}, "pd_isolation must be one of"),
        ({"realtime_priority": 100}, "realtime_priority must be 0..99"),
        ({"realtime_priority": -1}, "realtime_priority must be 0..99"),
    ],
)
@pytest.mark.parametrize("interface", ["virtual", "socketcan"])
def test_bad_isolation_or_priority_is_refused_at_construction(kw, match, interface):
    cfg = AllegroConfig(interface=interface, channel="unused", **kw)
    with pytest.raises(AllegroConfigError, match=match):
        make_allegro_hand(cfg)
    with pytest.raises(AllegroConfigError, match=match):
        AllegroHand(cfg)
    with pytest.raises(AllegroConfigError, match=match):
        AllegroHandProcess(cfg)


# ----------------------------------------------------------------------------------------------------------
# AllegroHandProcess against the simulated hand
# ----------------------------------------------------------------------------------------------------------


def test_connect_runs_the_startup_sequence_and_disconnect_the_shutdown(link):
    shm_before = shm_blocks(os.getpid())
    with start_sim(link, serial="SAH040P7") as sim:
        hand = AllegroHandProcess(proc_config(link))
        hand.connect()
        try:
            pid = hand.pd_pid
            assert pid is not None and pid != os.getpid() and not process_gone(pid)
            wait_for(lambda: len(sim.received_pwm()) >= NF, what="first torques")
            frames = sim.received()
            assert [(f.arbitration_id, f.data, f.is_remote) for f in frames[:5]] == [
                (0x104, b"", False),  # SYSTEM_OFF
                (0x200, b"", True),  # RTR HAND_INFO
                (0x220, b"", True),  # RTR SERIAL
                (0x204, bytes([3, 0, 0, 0, 0, 0]), False),  # SET_PERIOD {3, 0, 0}
                (0x100, b"", False),  # SYSTEM_ON
            ]
            assert [f.arbitration_id for f in frames[5 : 5 + NF]] == [p.wire_id(i) for i in p.SET_TORQUE_IDS]
            info = hand.info()
            assert info["serial"] == "SAH040P7" and info["hw_version"] == 4 and info["hand_type"] == "left"
            assert hand.connected
        finally:
            hand.disconnect()
        assert not hand.connected and hand.pd_pid is None
        assert process_gone(pid)
        wait_for(lambda: not sim.servo_on, what="servos off")
        assert summary(sim.received()[-2:]) == [SET_PERIOD_OFF, SYSTEM_OFF]
        assert sim.period_ms == 0
        assert shm_blocks(os.getpid()) <= shm_before  # none of this test's left
        after = hand.health()
        assert not after["connected"] and set(after) == set(AllegroHand(proc_config(link)).health())
        n = len(sim.received())
        hand.disconnect()  # idempotent
        assert len(sim.received()) == n
        assert sim.link_error is None


@pytest.fixture(scope="module")
def rig(link_dir):
    """One PD process shared by the behaviour tests below (a start costs a fresh interpreter)."""
    d = os.path.join(link_dir, "rig")
    os.mkdir(d)
    link = link_pair(d)
    sim = start_sim(link)
    # Small steps, to see the rate limit; a long stale_target_s, so slow moves are never held short.
    hand = AllegroHandProcess(proc_config(link, max_step_rad=0.002, stale_target_s=10.0))
    hand.connect()
    yield sim, hand
    hand.set_gains(kp=600.0, kd=15.0)
    hand.disconnect()
    sim.stop()


@pytest.fixture
def rig_home(rig):
    """The shared rig, back at the home pose with the default gains before each test."""
    sim, hand = rig
    hand.set_gains(kp=600.0, kd=15.0)
    home = DEFAULT_PROFILE.home_pose_all.copy()
    hand.set_targets(home)
    wait_for(lambda: np.allclose(hand.target()[0], home, atol=1e-9), what="target back at home")
    assert hand.error() is None
    return sim, hand


def test_set_targets_drive_the_simulated_hand_to_the_target(rig_home):
    sim, hand = rig_home
    target = DEFAULT_PROFILE.home_pose_all.copy()
    target[1] += 0.4  # index proximal
    target[13] += 0.3  # thumb j1
    target[0] -= 0.2  # index ab/adduction
    hand.set_targets(target)
    wait_for(lambda: np.max(np.abs(sim.q - target)) < 0.01, what="hand at target")
    wait_for(lambda: np.max(np.abs(hand.state().q - target)) < 0.02, what="the driver measures the pose")
    q_t, t_ns = hand.target()
    np.testing.assert_allclose(q_t, target, atol=1e-9)
    assert 0 < t_ns <= time.monotonic_ns()  # one monotonic clock for both processes
    assert hand.error() is None


def test_state_timestamps_increase_and_cycles_grow(rig_home):
    _, hand = rig_home
    s1 = hand.state()
    assert s1 is not None
    assert s1.q.shape == (N,) and s1.qdot.shape == (N,) and s1.pwm.shape == (N,)
    assert s1.q.dtype == np.float64
    wait_for(lambda: hand.state().cycle > s1.cycle + 20, what="more cycles")
    s2 = hand.state()
    assert s2.timestamp_ns > s1.timestamp_ns
    assert s2.timestamp_ns <= time.monotonic_ns()
    seen = [hand.state() for _ in range(50)]
    cycles = [s.cycle for s in seen]
    stamps = [s.timestamp_ns for s in seen]
    assert cycles == sorted(cycles) and stamps == sorted(stamps)  # never a torn or older state


def test_target_reflects_the_rate_limited_target(rig_home):
    _, hand = rig_home
    step = hand.config.max_step_rad
    c0 = hand.state().cycle  # read before the start target: bounds the cycles that moved it
    start = hand.target()[0]
    goal = DEFAULT_PROFILE.clip_to_limits(start + 0.3)
    hand.set_targets(goal)
    for _ in range(30):
        moved = np.max(np.abs(hand.target()[0] - start))
        cycles = hand.state().cycle - c0  # read after the target
        assert moved <= step * cycles + 1e-9
        time.sleep(0.005)
    wait_for(lambda: np.allclose(hand.target()[0], goal, atol=1e-9), what="target reaches the goal")


def test_health_reports_the_pd_process(rig_home):
    _, hand = rig_home
    wait_for(lambda: hand.health()["cycles"] > 10, what="cycles")
    h = hand.health()
    assert h["pd_isolation"] == "process"
    assert h["pd_pid"] == hand.pd_pid and h["pd_pid"] != os.getpid() and not process_gone(h["pd_pid"])
    assert h["connected"] and h["cycles"] > 10 and h["error"] is None
    assert h["rate_hz"] > 0 and h["latency_us_p50"] is not None
    assert h["realtime"] is False  # realtime_priority 0: the normal scheduler


def test_health_and_info_keys_match_the_in_process_driver_at_all_times(rig_home):
    _, hand = rig_home
    reference = AllegroHand(AllegroConfig(interface="virtual", channel="unused"))
    idle = AllegroHandProcess(AllegroConfig(interface="socketcan"))  # never connected: no process
    assert set(idle.health()) == set(reference.health()) == set(hand.health())
    assert idle.health()["cycles"] == 0 and idle.health()["pd_isolation"] == "process"
    assert set(idle.info()) == set(reference.info()) == set(hand.info())
    assert idle.info()["hw_version"] is None and hand.info()["hw_version"] == 4


def test_set_gains_is_validated_here_and_takes_effect_there(rig_home):
    sim, hand = rig_home
    with pytest.raises(AllegroConfigError, match="kp has 2 values"):
        hand.set_gains(kp=[1.0, 2.0])
    with pytest.raises(AllegroConfigError, match=">= 0"):
        hand.set_gains(kd=-1.0)
    far = DEFAULT_PROFILE.home_pose_all.copy()
    far[1] += 0.5
    hand.set_gains(kp=0.0, kd=0.0)  # no torque whatever the error
    hand.set_targets(far)
    wait_for(lambda: np.allclose(hand.target()[0], far, atol=1e-9), what="target in force")
    sim.clear_received()
    wait_for(lambda: len(sim.received_pwm()) >= 8 * NF, what="torques with zero gains")
    assert all(v == 0 for _, _, values in sim.received_pwm() for v in values)
    hand.set_gains(kp=600.0, kd=15.0)
    wait_for(lambda: np.max(np.abs(sim.q - far)) < 0.01, what="hand at target with the gains back")


def test_request_info_answers_from_the_pd_process(rig_home):
    sim, hand = rig_home
    sim.clear_received()
    hand.request_info()
    wait_for(lambda: any(f.arbitration_id == 0x200 and f.is_remote for f in sim.received()), what="RTR HAND_INFO")
    wait_for(lambda: hand.info()["servo_on"], what="fresh HAND_INFO with the servos on")


def test_unsupported_hardware_is_refused_across_the_process_boundary(link):
    shm_before = shm_blocks(os.getpid())
    with start_sim(link, hw_version=5) as sim:
        hand = AllegroHandProcess(proc_config(link))
        with pytest.raises(UnsupportedHardwareError, match="hardware version 5"):
            hand.connect()
        assert not hand.connected and hand.pd_pid is None
        ids = [f.arbitration_id for f in sim.received()]
        assert 0x204 not in ids and 0x100 not in ids  # never started streaming or servos
        assert not sim.servo_on
        assert shm_blocks(os.getpid()) <= shm_before  # none of this test's left


def test_watchdog_trip_in_the_pd_process_reaches_error(link):
    shm_before = shm_blocks(os.getpid())
    with start_sim(link) as sim:
        hand = AllegroHandProcess(proc_config(link, watchdog_s=0.5))  # shorter ones tripped early on a busy host
        hand.connect()
        try:
            hand.set_targets(DEFAULT_PROFILE.home_pose_all + 0.05)
            wait_for(lambda: hand.health()["cycles"] > 5, what="cycles")
            assert hand.error() is None
            sim.clear_received()
            sim.stop_streaming()
            wait_for(lambda: hand.error() is not None, what="watchdog trip")
            err = hand.error()
            assert isinstance(err, AllegroWatchdogError) and isinstance(err, DriverError)
            assert "watchdog" in str(err)
            assert hand.error() is err  # kept
            wait_for(lambda: not sim.servo_on, what="servos off")
            frames = sim.received()
            off = min(i for i, f in enumerate(frames) if f.arbitration_id == 0x104)
            assert summary(frames[off - NF : off + 1]) == [
                (p.wire_id(i), bytes(p.FINGER_DLC)) for i in p.SET_TORQUE_IDS
            ] + [SYSTEM_OFF]
            assert np.all(sim.pwm == 0)
            h = hand.health()
            assert h["watchdog_trips"] == 1 and "watchdog" in h["error"]
        finally:
            hand.disconnect()
        assert shm_blocks(os.getpid()) <= shm_before  # none of this test's left


def test_a_killed_pd_process_is_reported_by_error(link):
    shm_before = shm_blocks(os.getpid())
    with start_sim(link) as sim:
        hand = AllegroHandProcess(proc_config(link))
        hand.connect()
        try:
            pid = hand.pd_pid
            wait_for(lambda: hand.health()["cycles"] > 5, what="cycles")
            os.kill(pid, signal.SIGKILL)
            wait_for(lambda: hand.error() is not None, what="the PD process's death noticed")
            err = hand.error()
            assert isinstance(err, AllegroBusError)
            assert "PD process" in str(err) and "died" in str(err)
            assert hand.health()["error"]
        finally:
            hand.disconnect()  # must not raise or hang with the process gone
        assert not hand.connected
        assert shm_blocks(os.getpid()) <= shm_before  # none of this test's left
        assert sim.link_error is None  # the hand's end survives the driver's death


_CALLER = textwrap.dedent(
    """
    import sys, time
    from tasa_data.drivers.allegro.driver import AllegroConfig
    from tasa_data.drivers.allegro.process import AllegroHandProcess
    drv, peer = sys.argv[1], sys.argv[2]
    cfg = AllegroConfig(interface="tasa_link", channel=drv, bus_kwargs={"peer": peer}, pd_isolation="process",
                        watchdog_s=0.5, connect_timeout_s=5.0, realtime_priority=0)
    hand = AllegroHandProcess(cfg)
    hand.connect()
    print("connected", hand.pd_pid, flush=True)
    time.sleep(120)
    """
)


def test_an_orphaned_pd_process_turns_the_hand_off_and_exits(link):
    with start_sim(link) as sim:
        caller = subprocess.Popen(
            [sys.executable, "-c", _CALLER, *link], stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True
        )
        try:
            ready, _, _ = select.select([caller.stdout], [], [], 60.0)
            line = caller.stdout.readline() if ready else ""
            assert line.startswith("connected"), f"the caller script did not connect: {line!r}"
            pd_pid = int(line.split()[1])
            wait_for(lambda: sim.servo_on and len(sim.received_pwm()) > NF, what="PD loop running")
            caller.kill()  # SIGKILL: no atexit, no disconnect
            caller.wait(timeout=10.0)
        finally:
            if caller.poll() is None:
                caller.kill()
                caller.wait(timeout=10.0)
            caller.stdout.close()
        wait_for(lambda: not sim.servo_on and sim.period_ms == 0, what="the orphaned PD process turning the hand off")
        assert summary(sim.received()[-2:]) == [SET_PERIOD_OFF, SYSTEM_OFF]
        wait_for(lambda: process_gone(pd_pid), what="the orphaned PD process exiting")
        assert shm_blocks(caller.pid) == set()  # the shared block does not outlive both processes


# ----------------------------------------------------------------------------------------------------------
# the simulated hand catches up after a host stall
# ----------------------------------------------------------------------------------------------------------


class _StallOnce:
    """An external torque hook that sleeps once when armed: a host stall of the sim's thread."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.armed = threading.Event()
        self.done = threading.Event()

    def __call__(self, q, qd):
        if self.armed.is_set() and not self.done.is_set():
            time.sleep(self.seconds)
            self.done.set()
        return np.zeros_like(q)


def _stream(sim: SimulatedAllegro, bus: can.BusABC, period_ms: int = 3) -> None:
    bus.send(p.frame(p.SET_PERIOD, p.encode_period(period_ms, 0, 0)))
    bus.send(p.frame(p.SYSTEM_ON, b""))
    wait_for(lambda: sim.pose_sets_sent > 20, what="streaming")


def _periods_elapsed(stats: dict, period_s: float) -> float:
    # stream_stats' rate is sets / elapsed, so elapsed / period follows from the two.
    return stats["pose_sets_sent"] / stats["rate_hz"] / period_s


@pytest.fixture
def sim_bus():
    channel = f"test-allegro-catchup-{os.getpid()}-{time.monotonic_ns()}"
    bus = can.Bus(interface="virtual", channel=channel)
    yield channel, bus
    bus.shutdown()


def test_sim_sends_the_sets_it_was_late_for(sim_bus):
    channel, bus = sim_bus
    stall = _StallOnce(0.03)  # ten 3 ms periods
    # A backlog far above the stall, so load on the test machine never makes it skip periods either.
    with SimulatedAllegro(channel, max_backlog_sets=300) as sim:
        sim.set_external_torque(stall)
        _stream(sim, bus)
        stall.armed.set()
        assert stall.done.wait(10.0)
        period = sim.period_ms / 1000.0

        def caught_up():
            s = sim.stream_stats()
            return s["pose_sets_sent"] >= _periods_elapsed(s, period) - 3

        wait_for(caught_up, what="the sets of the stalled periods sent")
        s = sim.stream_stats()
        assert s["late_sets"] > 0
        assert s["late_periods"] == 0  # nothing skipped
        assert s["pose_sets_sent"] <= _periods_elapsed(s, period) + 1  # never more sets than periods


def test_sim_skips_and_counts_periods_beyond_its_backlog(sim_bus):
    channel, bus = sim_bus
    stall = _StallOnce(0.1)  # about 33 periods, against a backlog of 5
    with SimulatedAllegro(channel, max_backlog_sets=5) as sim:
        sim.set_external_torque(stall)
        _stream(sim, bus)
        stall.armed.set()
        assert stall.done.wait(10.0)
        period = sim.period_ms / 1000.0
        wait_for(lambda: sim.late_periods > 0, what="skipped periods counted")

        def accounted():
            s = sim.stream_stats()
            return s["pose_sets_sent"] + s["late_periods"] >= _periods_elapsed(s, period) - 3

        wait_for(accounted, what="every period sent or counted as skipped")
        s = sim.stream_stats()
        assert s["late_periods"] >= 33 - 5 - 10  # most of the stall beyond the backlog (slack for the load)
        assert s["late_sets"] > 0
        assert s["pose_sets_sent"] < _periods_elapsed(s, period)  # the skipped ones were not sent


# ----------------------------------------------------------------------------------------------------------
# no shared block left in /dev/shm by a process killed with SIGKILL
# ----------------------------------------------------------------------------------------------------------

_CONNECTING_CALLER = textwrap.dedent(
    """
    import sys, time
    from tasa_data.drivers.allegro.driver import AllegroConfig
    from tasa_data.drivers.allegro.process import AllegroHandProcess
    drv, peer = sys.argv[1], sys.argv[2]
    cfg = AllegroConfig(interface="tasa_link", channel=drv, bus_kwargs={"peer": peer}, pd_isolation="process",
                        watchdog_s=0.5, connect_timeout_s=5.0, realtime_priority=0)
    hand = AllegroHandProcess(cfg)
    print("connecting", flush=True)
    hand.connect()
    time.sleep(120)
    """
)


@pytest.mark.parametrize("delay_s", [0.05, 0.4])
def test_a_caller_killed_while_its_pd_process_starts_leaves_no_shared_block(link, delay_s):
    # The PD process takes about a second to start (a fresh interpreter importing python-can): the window in
    # which a block made by name, and unlinked only by the child, stayed in /dev/shm after a SIGKILL.
    with start_sim(link):
        caller = subprocess.Popen(
            [sys.executable, "-c", _CONNECTING_CALLER, *link], stdout=subprocess.PIPE, stdin=subprocess.DEVNULL,
            text=True,
        )  # fmt: skip
        try:
            ready, _, _ = select.select([caller.stdout], [], [], 60.0)
            assert ready and caller.stdout.readline().startswith("connecting")
            time.sleep(delay_s)
            caller.send_signal(signal.SIGKILL)
            caller.wait(timeout=10.0)
        finally:
            if caller.poll() is None:
                caller.kill()
                caller.wait(timeout=10.0)
            caller.stdout.close()
        assert shm_blocks(caller.pid) == set()


def test_a_shared_block_is_unlinked_as_soon_as_it_is_made_and_stale_ones_are_removed(tmp_path):
    from tasa_data.drivers.allegro.shm import SHM_PREFIX, _Block, remove_stale_blocks

    block = _Block(_Block.new_path(), 16, create=True)
    try:
        assert not os.path.exists(block.path) and block.fd is not None  # only the fd names it
        block.ints[0] = 7
    finally:
        block.close(unlink=True)
    # Files an earlier version left: the creator's pid is dead for one, alive (this process) for the other.
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f"{SHM_PREFIX}-{dead.pid}-123"
    alive = tmp_path / f"{SHM_PREFIX}-{os.getpid()}-456"
    other = tmp_path / "tasa-board-1-2"
    for f in (stale, alive, other):
        f.write_bytes(b"\0" * 8)
    assert remove_stale_blocks(str(tmp_path)) == [str(stale)]
    assert not stale.exists() and alive.exists() and other.exists()
