"""The simulated rig behind the three fakes: the real drivers see a moving leader, a MuJoCo hand in contact, taxels."""

import os
import time

import numpy as np
import pytest

from tasa_data.hand import DEFAULT_PROFILE
from tasa_data.sim.rig import SimRig

P = DEFAULT_PROFILE


def _wait(cond, timeout=10.0, step=0.02):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = cond()
        if v:
            return v
        time.sleep(step)
    raise AssertionError("condition not met in time")


def _wait_simulated(rig, cond, sim_budget_s: float = 10.0, wall_cap_s: float = 180.0):
    """cond() within `sim_budget_s` of the world's simulated time: a busy host slows the world, which only makes
    the wait longer; the wall-clock cap catches a world that stopped."""
    start, cap = rig.stats()["sim_s"], time.monotonic() + wall_cap_s
    while time.monotonic() < cap:
        v = cond()
        if v:
            return v
        if rig.stats()["sim_s"] - start > sim_budget_s:
            break
        time.sleep(0.02)
    sim = rig.stats()["sim_s"] - start
    raise AssertionError(f"condition not met within {sim:.1f} s of simulated time (wall cap {wall_cap_s:g} s)")


@pytest.mark.e2e
def test_real_drivers_run_against_the_simulated_rig():
    from tasa_data.drivers.allegro.driver import AllegroHand
    from tasa_data.drivers.dynamixel.driver import DynamixelLeader
    from tasa_data.drivers.xela.driver import XelaStream

    with SimRig(seed=3) as rig:
        other = SimRig(seed=4)
        assert other.channel != rig.channel  # one virtual CAN channel per rig
        other.stop()
        leader = DynamixelLeader(rig.leader_config(), serial=rig.leader_serial())
        hand = AllegroHand(rig.allegro_config())
        xela = XelaStream(rig.xela_config())
        with leader, hand, xela:
            targets = _wait(leader.follower_targets)
            np.testing.assert_allclose(targets[0], rig._plan[0], atol=0.01)  # the operator's plan, through counts
            seen, contact = [], False
            t0 = time.monotonic()
            while time.monotonic() - t0 < 5.0 and not (contact and len(seen) > 50):
                ft = leader.follower_targets()
                hand.set_targets(ft[0])
                seen.append(ft[0])
                contact |= bool(rig.ground_truth()["contact"].any())
                time.sleep(0.01)
            assert np.ptp(np.asarray(seen), axis=0).max() > 0.1  # the operator moves the leader
            st = hand.state()
            assert st is not None and np.all(np.isfinite(st.q))
            sample = _wait(xela.latest)
            assert sample.values.shape == P.tactile_shape
            gt = rig.ground_truth()
            assert gt["self_force"].shape == (P.n_tactile,) and gt["contact"].shape == (P.n_tips,)
            assert gt["timestamp_ns"] > 0
            assert rig.success() is None
            # One integrator: the hand reports MuJoCo's joints (the world steps under the driver's PWM torques).
            assert rig.allegro._dyn is not None
            with rig.allegro._lock, rig._lock:  # the hand thread's order: its lock, then the world's
                np.testing.assert_allclose(rig.allegro._q[list(P.active_joint_indices)], rig.world.q, atol=1e-12)
            stats = rig.stats()
            assert stats["sim_s"] > 0.5 * stats["wall_s"]  # the world keeps up with the hand's clock
            print("SimRig", {k: round(v, 2) for k, v in stats.items()})
            assert stats["realtime_factor"] > 3.0  # simulated seconds per CPU second of the world
            rig.set_operator_enabled(False)
            time.sleep(0.1)
            held = leader.follower_targets()[0]
            time.sleep(0.3)
            np.testing.assert_allclose(leader.follower_targets()[0], held, atol=1e-3)  # the leader holds still


@pytest.mark.e2e
def test_object_rig_reports_success_and_resets():
    with SimRig(task="coin", condition={"coin": "1yen", "slot": "right"}, seed=2) as rig:
        _wait_simulated(rig, lambda: rig.ground_truth()["external_contact"].all())
        assert rig.success() is False
        rig.reset_episode(seed=9)
        assert rig.seed == 9 and rig.success() is False


def test_rig_rejects_unknown_conditions():
    from tasa_data.datasets.tasks import UnknownConditionError

    with pytest.raises(UnknownConditionError):
        SimRig(task="pencil", condition={"diameter": 0.8, "angle": 0})


# ----------------------------------------------------------------------------------------------------------
# the simulated rig in a sim-world process of its own (tasa_data/sim/host.py)
# ----------------------------------------------------------------------------------------------------------


def _gone(pid: int) -> bool:
    """The process has exited (a zombie nobody reaped counts as exited)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


@pytest.mark.e2e
def test_the_sim_process_serves_the_drivers_and_the_ground_truth_across_the_boundary():
    import os

    from tasa_data.drivers.allegro.process import make_allegro_hand
    from tasa_data.drivers.board import SampleBoard
    from tasa_data.drivers.xela.driver import XelaStream
    from tasa_data.sim.host import SimRigProcess

    with SimRigProcess(seed=3) as rig:
        pid = rig.pid
        assert pid is not None and pid != os.getpid() and not _gone(pid)
        assert rig.error() is None and rig.calibration is not None and len(rig.leader_ids) == P.n_joints
        # The leader's counts: in shared memory, renewed by the operator in the sim-world process.
        desc, slot = rig.leader_counts_board()
        counts = SampleBoard.attach(desc)
        try:
            first = counts.read(slot)
            assert first is not None and first[0].shape == (P.n_joints,)
            moved = _wait(lambda: (c := counts.read(slot)) is not None and np.any(c[0] != first[0]))
            assert moved
        finally:
            counts.close()
        # The real drivers reach the simulated hand over its CAN link and the fake XELA server over loopback.
        cfg = rig.allegro_config()
        assert cfg.simulated and cfg.bus_kwargs["peer"]
        with make_allegro_hand(cfg) as hand, XelaStream(rig.xela_config()) as xela:
            st = _wait(hand.state)
            assert np.all(np.isfinite(st.q))
            sample = _wait(xela.latest)
            assert sample.values.shape == P.tactile_shape
            assert rig.allegro.streaming is True  # the fake, reached in its process
        # Fault injection (reliability/faults.py, xela_kill) stops and restarts the fake XELA server in its process;
        # the fluent start() does not try to send the server itself back over the pipe.
        port = int(rig.xela.url.rsplit(":", 1)[1])
        rig.xela.stop()
        rig.xela.port = port
        assert rig.xela.start() is None
        with XelaStream(rig.xela_config()) as xela:
            assert _wait(xela.latest).values.shape == P.tactile_shape
        # The ground truth crosses the boundary whole, and ground_truth_at picks the entry current at a past time.
        gt = rig.ground_truth()
        assert gt["self_force"].shape == (P.n_tactile,) and gt["contact"].shape == (P.n_tips,)
        t_mid = gt["timestamp_ns"]
        _wait(lambda: rig.ground_truth()["timestamp_ns"] > t_mid)
        at = rig.ground_truth_at(t_mid)
        assert at is not None and at["timestamp_ns"] == t_mid
        np.testing.assert_array_equal(at["self_force"], gt["self_force"])
        assert rig.ground_truth_at(t_mid - 60 * 10**9) is None  # older than the history kept
        assert rig.success() is None
        rig.reset_episode(seed=9)
        assert rig.seed == 9
        assert rig.ground_truth_at(t_mid) is None  # a new world's history: nothing from before the reset
        st = rig.stats()
        assert st["sim_s"] > 0 and st["pose_sets_sent"] > 0
        with pytest.raises(Exception, match="leader_counts_board"):
            rig.leader_serial()
    _wait(lambda: _gone(pid), timeout=10.0)  # stop() ends the process
    assert rig.error() is None  # a stop is not a failure


def test_the_sim_world_runs_below_the_readers_where_real_time_is_permitted():
    """The stand-in for hardware yields to the host's readers (FIFO peers would make a reader wait out its bursts)."""
    from tasa_data.drivers.reader_process import READER_PRIORITY, SIM_DEVICE_PRIORITY
    from tasa_data.drivers.xela.process import XelaStreamProcess
    from tasa_data.sim.host import SimRigProcess

    def sched(pid: int) -> tuple[int, int]:
        return os.sched_getscheduler(pid), os.sched_getparam(pid).sched_priority

    with SimRigProcess(seed=4) as rig, XelaStreamProcess(rig.xela_config(), profile=P) as stream:
        world, reader = sched(rig.pid), sched(stream.reader_pid)
    if reader[0] != os.SCHED_FIFO:
        pytest.skip("SCHED_FIFO is not permitted here, so both run at normal scheduling")
    assert reader == (os.SCHED_FIFO, READER_PRIORITY)
    assert world == (os.SCHED_FIFO, SIM_DEVICE_PRIORITY) and SIM_DEVICE_PRIORITY < READER_PRIORITY


def test_a_bad_condition_fails_before_a_sim_process_starts():
    from tasa_data.datasets.tasks import UnknownConditionError
    from tasa_data.sim.host import SimRigProcess

    with pytest.raises(UnknownConditionError):
        SimRigProcess(task="pencil", condition={"diameter": 0.8, "angle": 0})


_ORPHAN = """
import os
from tasa_data.sim.host import SimRigProcess
rig = SimRigProcess(seed=1).start()
print(rig.pid, flush=True)
os.kill(os.getpid(), 9)  # the recorder dies without a word to its simulated rig
"""


@pytest.mark.e2e
def test_an_orphaned_sim_process_exits():
    import signal
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _ORPHAN], capture_output=True, text=True, timeout=120)
    assert out.returncode == -signal.SIGKILL, out.stderr
    pid = int(out.stdout.split()[0])
    _wait(lambda: _gone(pid), timeout=10.0)


@pytest.mark.e2e
def test_a_killed_sim_process_faults_the_episode_naming_the_simulated_rig(tmp_path, host_floor):
    import os
    import signal
    import threading

    from conftest import open_gate

    from tasa_data.datasets.tasks import get_task
    from tasa_data.datasets.writer import AsyncEpisodeWriter, DatasetWriter
    from tasa_data.recorders.control import HeadlessControl
    from tasa_data.recorders.rig import Rig
    from tasa_data.recorders.rig_config import RigConfig
    from tasa_data.recorders.session import RecordingSession, SessionSettings
    from tasa_data.sim.host import SimRigProcess

    rig = Rig(RigConfig().with_backend("sim"), task="self_touch").connect()
    try:
        assert isinstance(rig.sim, SimRigProcess)  # the default: the world out of the recorder's process
        pid, scratch = rig.sim.pid, rig.sim.scratch
        assert pid is not None and os.path.isdir(scratch)
        settings = SessionSettings(
            episodes=1, episode_frames=200, baseline_s=0.2, fault_after_s=0.3, max_faults=1, quality=open_gate()
        )
        control = HeadlessControl(printer=lambda m: None)
        with AsyncEpisodeWriter(DatasetWriter(tmp_path / "ds", "self_touch", rig="sim")) as aw:
            session = RecordingSession(rig, aw, get_task("self_touch"), {}, settings, control)

            def kill_at_tick_3() -> None:
                end = time.monotonic() + 30
                while time.monotonic() < end:
                    sync = session._sync
                    if sync is not None and sync.stats.ticks >= 3:
                        os.kill(pid, signal.SIGKILL)
                        return
                    time.sleep(0.01)

            killer = threading.Thread(target=kill_at_tick_3, daemon=True)
            killer.start()
            results = session.run()
            killer.join(5)
            assert aw.flush(60)
        reason = results[0].reason or ""
        if "sim-world" not in reason:  # another stream's timing fault came first
            host_floor.excuse("the killed sim-world process was not what stopped the episode", reason)
        assert [r.status for r in results] == ["faulted"] and 3 <= results[0].frames < 200
        assert "sim-world process" in reason and "simulated rig" in reason and "killed by signal 9" in reason, reason
        assert "cable" not in reason
        assert any("sim-world" in m and "not saved" in m for m in control.messages)
        assert _gone(pid)
    finally:
        rig.disconnect()
    assert not os.path.exists(scratch)  # the killed process's folder did not stay behind in the temp folder


def test_the_in_process_simulated_rig_stays_available():
    from tasa_data.recorders.rig import Rig
    from tasa_data.recorders.rig_config import RigConfig

    cfg = RigConfig().with_backend("sim")
    cfg.reader_isolation = "thread"
    with Rig(cfg, task="self_touch") as rig:
        assert type(rig.sim) is SimRig  # the world's threads in this process (debugging)
        assert rig.sim.ground_truth()["self_force"].shape == (P.n_tactile,)


def test_the_simulated_hand_is_driven_with_the_worlds_servo_stiffness():
    from tasa_data.hand import PWM_GLOBAL_MAX

    rig = SimRig(task="pencil", condition={"diameter": 0.7, "angle": -20}, seed=1)
    try:
        cfg, p = rig.allegro_config(), rig.preset
        # The driver's kp in PWM counts is the world's servo stiffness (what the generator and rollouts step) ...
        assert cfg.kp == pytest.approx(p.kp_nm_per_rad * p.pwm_per_nm)
        # ... through a V4's PWM-to-torque scale (hardware.md: PWM = torque x 1200).
        assert rig.allegro.max_torque_nm == pytest.approx(PWM_GLOBAL_MAX / 1200.0)
        assert 15.0 <= cfg.kd <= 30.0  # the vendor's range: what the 333 Hz loop on filtered joints carries
    finally:
        rig.stop()


@pytest.mark.e2e
def test_a_pencil_trial_through_the_leader_keeps_its_grip_across_a_reset(monkeypatch, host_floor):
    """The recorder's path: leader -> follower targets -> the driver's PD loop on the simulated hand. A reset teleports
    the hand into the new trial's grip; the world holds still until the drivers have caught up, and the driver grips
    as hard as the world's servo, so the lead stays in the pinch (it was flung out of the hand, or slid out of a grip
    at the hold threshold, before)."""
    import tasa_data.sim.rig as rig_module
    from tasa_data.drivers.allegro.driver import AllegroHand
    from tasa_data.drivers.dynamixel.driver import DynamixelLeader

    # A longer hold than the rig's 0.25 s, so that a busy host's 100 ms stall cannot carry the check below past it.
    monkeypatch.setattr(rig_module, "_RESET_HOLD_S", 1.0)
    with SimRig(task="pencil", condition={"diameter": 0.7, "angle": -20}, seed=4) as rig:
        leader = DynamixelLeader(rig.leader_config(), serial=rig.leader_serial())
        with leader, AllegroHand(rig.allegro_config()) as hand:

            def forward(sim_s: float) -> None:
                start = rig.stats()["sim_s"]
                cap = time.monotonic() + 120.0
                while rig.stats()["sim_s"] - start < sim_s and time.monotonic() < cap:
                    ft = leader.follower_targets()
                    if ft is not None:
                        hand.set_targets(ft[0])
                    time.sleep(0.005)

            forward(0.5)
            rig.reset_episode(seed=5)
            with rig._lock:
                settled = rig.world.grip_force().copy()  # the grip the world's own servo settled the trial with
                t_reset = rig.world.t
            time.sleep(0.1)
            with rig._lock:
                assert time.monotonic() < rig._hold_until and rig.world.t == t_reset  # held still meanwhile
            forward(0.5)
            with rig._lock:
                w = rig.world
                grip, dropped, held = w.grip_force().copy(), w.dropped, w.held()
            if not held or dropped:
                # The drivers, the leader loop and the world share this test's process (not the recorder's separate
                # ones): on a starved host they fall behind one another. The floor probe alone decides.
                host_floor.excuse("the lead left the pinch after the reset")
            assert held and not dropped, f"grip {grip} N after the reset (settled {settled} N)"
            i, j = w.i_idx, w.i_thb
            ratio = min(grip[i], grip[j]) / min(settled[i], settled[j])
            assert 0.6 < ratio < 1.6, f"the driver's grip {grip} N against the world servo's {settled} N"


def test_the_shared_leader_counts_are_the_operators_plan_step_renewed_once_per_step():
    with SimRig(seed=3) as rig:  # self-touch: a scripted plan, one step per 1/command_hz
        _, slot = rig.leader_counts_board()
        board = rig._counts_board
        hz = rig.preset.command_hz
        time.sleep(0.2)
        n0, t0 = board.published[slot], time.monotonic()
        checked = 0
        while time.monotonic() - t0 < 1.0:
            counts, t_ns = board.read(slot)
            k = int((t_ns / 1e9 - rig._t0) * hz)
            with rig._plan_lock:
                steps = [rig._plan[min(max(j, 0), len(rig._plan) - 1)] for j in (k - 1, k)]
            # the step current when the counts were published (or the one before, at a step's boundary)
            assert any(np.array_equal(counts, rig.calibration.follower_to_counts(s)) for s in steps)
            checked += 1
            time.sleep(0.013)
        renewals = (board.published[slot] - n0) / (time.monotonic() - t0)
    assert checked > 10
    # Once per plan step (the thread sleeps to just after each boundary), not at a fixed high rate.
    assert renewals <= 1.3 * hz + 25


def test_the_experts_target_reaches_the_shared_leader_counts_when_it_is_set():
    with SimRig(task="pencil", condition={"diameter": 2.0, "angle": 0}, seed=3) as rig:
        _, slot = rig.leader_counts_board()
        board = rig._counts_board
        moved = _wait(lambda: board.published[slot] > 5)
        assert moved
        # The world loop sets each target under the plan lock and wakes the sim-leader thread; the counts follow.
        for _ in range(20):
            with rig._plan_lock:
                target = rig._target.copy()
            want = rig.calibration.follower_to_counts(target)
            assert _wait(lambda want=want, target=target: np.array_equal(board.read(slot)[0], want)
                         or not np.array_equal(rig._target, target))  # fmt: skip
            time.sleep(0.011)
