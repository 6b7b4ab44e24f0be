"""Fault injection on the simulated rig (short forms of `make soak` and `make crash-trials`).

A stalled XELA server stops the episode and nothing of it is saved; CAN error frames are counted and
ride through; an Allegro stream stop longer than the watchdog turns torque off within the watchdog time;
every PWM the hand received stays within its cap; episodes saved before and after the faults are exactly
what was recorded; and tasa-record killed at random points loses no saved episode.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import open_gate

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from reliability.episodes import frames_digest, read_episode  # noqa: E402
from reliability.faults import HandSafetyMonitor, RigFaults, wait_for  # noqa: E402
from reliability.soak import TORQUE_OFF_SLACK_S, KeepingWriter  # noqa: E402

pytestmark = pytest.mark.e2e


def test_faults_on_the_simulated_rig_are_detected_and_handled(tmp_path, host_floor):
    pytest.importorskip("tasa_data.sim.rig")
    from tasa_data.datasets.tasks import get_task
    from tasa_data.datasets.writer import AsyncEpisodeWriter, DatasetWriter
    from tasa_data.recorders.control import HeadlessControl
    from tasa_data.recorders.rig import Rig
    from tasa_data.recorders.rig_config import RigConfig
    from tasa_data.recorders.session import RecordingSession, SessionSettings

    task = get_task("self_touch")
    root = tmp_path / "self_touch"
    inner = AsyncEpisodeWriter(DatasetWriter(root, task.name, rig="sim")).start()
    keeping = KeepingWriter(inner)
    rig = Rig(RigConfig().with_backend("sim"), task=task.name, seed=3)
    control = HeadlessControl(printer=lambda m: None)
    # A stall must fault whichever phase it lands in: an episode in progress (stale for fault_after_s), the baseline
    # capture, or the wait for fresh samples before the first tick (ready_timeout_s, below the 2 s stall: with the
    # default 5 s that wait would sit the stall out and start the episode when the sensor is back, faulting nothing).
    settings = SessionSettings(
        episodes=10**6,
        episode_frames=15,
        baseline_s=0.2,
        fault_after_s=0.5,
        max_faults=10,
        quality=open_gate(),
        ready_timeout_s=1.0,
    )
    try:
        rig.connect()
        faults = RigFaults(rig)
        wd = float(rig.hand.config.watchdog_s)
        safety = HandSafetyMonitor(faults.allegro, rig.hand.pwm_caps, wd).start()
        session = RecordingSession(rig, keeping, task, {}, settings, control)
        th = threading.Thread(target=session.run, name="test-session", daemon=True)
        th.start()

        def timing_faults() -> list[str]:  # what the host's load can explain: faults other than the injected
            return [r.reason for r in session.results if r.status == "faulted"]

        with host_floor.excusing("no episode saved before the faults", timing_faults):
            assert wait_for(lambda: len(keeping.kept) >= 1, 120), control.messages[-3:]

        # CAN error frames: counted by the driver, recording goes on.
        before = rig.hand.health()["error_frames"]
        faults.inject("can_errors", count=25)
        assert wait_for(lambda: rig.hand.health()["error_frames"] >= before + 25, 30)

        # XELA stalls for 4x the fault limit: the episode in progress stops, nothing partial is saved.
        n_results = len(session.results)
        faults.inject("xela_stall", duration_s=2.0)
        assert wait_for(lambda: any(r.status == "faulted" for r in session.results[n_results:]), 90)
        faulted = next(r for r in session.results[n_results:] if r.status == "faulted")
        # The stall stops the episode in progress or, when it lands in the next baseline capture or the wait for fresh
        # samples ("no fresh samples from tactile"), that attempt.
        assert "tactile" in faulted.reason or "no XELA frames" in faulted.reason, faulted.reason

        # ...and recording resumes once the sensor is back.
        saved = len(keeping.kept)
        with host_floor.excusing("no episode saved after the XELA stall", timing_faults):
            assert wait_for(lambda: len(keeping.kept) > saved, 120), control.messages[-3:]

        # The hand stops streaming for longer than the watchdog: torque off (SYSTEM_OFF) within it.
        ev = faults.inject("allegro_stop", duration_s=wd + 0.5)
        limit = wd + TORQUE_OFF_SLACK_S
        # The PD process is SCHED_FIFO; the monitor that sees its frames is a thread here (the host floor's view).
        with host_floor.excusing("torque off later than the watchdog and its slack", "watchdog timing"):
            assert wait_for(lambda: safety.torque_off_after(ev.start_ns, limit) is not None, limit + 5)
        assert rig.hand.error() is not None  # the watchdog latched: the user sees why
        control.request_quit()
        th.join(60)
        inner.flush(60)
        safety.stop()
        assert safety.torque_frames > 0
        assert safety.pwm_violations == []
    finally:
        control.request_quit()
        inner.close(60)
        rig.disconnect()
    assert keeping.errors == []
    assert len(keeping.kept) >= 2
    for idx, digest in keeping.kept.items():
        assert frames_digest(read_episode(root, idx)) == digest


def test_a_short_crash_trial_loses_no_saved_episode(tmp_path, host_floor):
    pytest.importorskip("tasa_data.sim.rig")
    from reliability.crash_trials import run_trials

    t0 = time.monotonic()
    try:
        summary = run_trials(
            tmp_path / "self_touch", trials=2, seed=1, rig="sim", cli_check_every=0, log=lambda m: None
        )
    except RuntimeError as e:  # a trial whose recorder never saved: the simulated devices starved
        host_floor.excuse("a crash trial saved no episode", str(e))
        raise
    assert summary["problems"] == [], summary["problems"]
    assert summary["saved_episodes_lost"] == 0
    assert summary["kills"]["SIGKILL"] + summary["kills"]["SIGTERM"] == 2
    assert summary["episodes_saved"] >= 2
    assert time.monotonic() - t0 < 600
