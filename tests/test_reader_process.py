"""Device readers in processes of their own (drivers/reader_process.py): the XELA client, the camera and the
leader's sync-read loop keep the in-process drivers' interface, publish into the recorder's board from their
process, fault the episode with the device named when killed, and exit when orphaned."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
from conftest import open_gate

from tasa_data.datasets.tasks import get_task
from tasa_data.datasets.writer import AsyncEpisodeWriter, DatasetWriter
from tasa_data.drivers.board import SampleBoard, SlotSpec
from tasa_data.drivers.dynamixel.config import DynamixelLeaderConfig
from tasa_data.drivers.dynamixel.driver import DynamixelLeader
from tasa_data.drivers.dynamixel.process import DynamixelLeaderProcess
from tasa_data.drivers.dynamixel.protocol import DynamixelError
from tasa_data.drivers.xela.config import XelaConfig
from tasa_data.drivers.xela.driver import XelaStream
from tasa_data.drivers.xela.process import XelaStreamProcess
from tasa_data.hand import DEFAULT_PROFILE
from tasa_data.recorders.camera import CameraConfig
from tasa_data.recorders.control import HeadlessControl
from tasa_data.recorders.fake_devices import fake_leader_calibration
from tasa_data.recorders.rig import Rig
from tasa_data.recorders.rig_config import CameraDevice, RigConfig
from tasa_data.recorders.session import RecordingSession, SessionSettings

PROFILE = DEFAULT_PROFILE
PENCIL = {"diameter": 1.4, "angle": 10}
FAKE_XELA = ("tasa_data.drivers.xela.fake:FakeXelaServer", {"layout": "per_tip", "rate_hz": 100.0, "profile": PROFILE})


def wait_for(fn, timeout: float = 20.0, what: str = "condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = fn()
        if v:
            return v
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


def gone(pid: int) -> bool:
    """The process has exited (a zombie nobody reaped counts as exited)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


def leader_process(ids=None) -> DynamixelLeaderProcess:
    cfg = DynamixelLeaderConfig(baudrate=1_000_000)
    ids = cfg.resolved_ids(PROFILE) if ids is None else ids
    spec = ("tasa_data.recorders.fake_devices:scripted_leader_chain", {"ids": ids, "seed": 0, "profile": PROFILE})
    leader = DynamixelLeaderProcess(cfg, profile=PROFILE, serial_factory=spec)
    leader.set_calibration(fake_leader_calibration(PROFILE, ids))
    return leader


def test_the_xela_reader_process_keeps_the_stream_interface():
    stream = XelaStreamProcess(XelaConfig(), profile=PROFILE, fake=FAKE_XELA)
    assert stream.latest() is None and stream.error() is None and not stream.connected
    assert set(XelaStream(XelaConfig()).health()) <= set(stream.health())  # every key before connect
    with stream:
        pid = stream.reader_pid
        assert pid is not None and pid != os.getpid() and stream.connected
        assert stream.config.url.startswith("ws://127.0.0.1:")
        first = stream.latest()
        assert first is not None and first.values.shape == PROFILE.tactile_shape and first.values.dtype == np.float32
        wait_for(lambda: stream.latest().counter > first.counter + 5, what="new XELA frames")
        board = SampleBoard([SlotSpec("tactile", (PROFILE.n_tactile,))])
        try:
            stream.publish_into(board, "tactile")
            wait_for(lambda: board.published["tactile"] > 5, what="frames published from the reader process")
            value, ts = board.read("tactile")
            assert value.shape == (PROFILE.n_tactile,) and 0 < ts <= time.monotonic_ns()
        finally:
            stream.stop_publishing("tactile")
            board.close()
        baseline = stream.capture_baseline(0.2)
        s = stream.latest()
        assert s.baseline_applied and np.allclose(s.raw - baseline, s.values, atol=1e-3)
        assert np.array_equal(stream.baseline, baseline)
        h = stream.health()
        assert h["reader_isolation"] == "process" and h["reader_pid"] == pid and h["frames_received"] > 5
        assert h["rate_hz"] > 0 and h["error"] is None
        fake = stream.remote_fake()
        assert fake.url == stream.config.url
        fake.stall(0.5)
        time.sleep(0.3)
        assert time.monotonic_ns() - stream.latest().timestamp_ns > 0.15e9  # the stall reached the hosted server
    assert gone(pid) and stream.latest() is not None  # the last sample stays readable


def test_the_leader_reader_process_keeps_the_leader_interface():
    leader = leader_process()
    assert leader.follower_targets() is None and leader.error() is None
    assert set(DynamixelLeader(DynamixelLeaderConfig(), profile=PROFILE).health()) <= set(leader.health())
    with leader:
        pid = leader.reader_pid
        wait_for(lambda: leader.latest() is not None, what="a leader sample")
        first = leader.latest()
        assert first.angles.shape == (PROFILE.n_joints,) and first.seq >= 1
        wait_for(lambda: leader.latest().seq > first.seq + 10, what="new leader reads")
        q, ts = leader.follower_targets()
        assert q.shape == (PROFILE.n_joints,) and np.all(q >= PROFILE.joint_limits[:, 0] - 1e-9)
        assert leader.follower_targets()[1] == ts or leader.follower_targets()[1] > ts  # the newest read
        assert leader.models and all(m == 1200 for m in leader.models.values())
        h = leader.health()
        assert h["reader_isolation"] == "process" and h["reader_pid"] == pid and h["reading"] and h["reads"] > 10
        assert h["calibration_id"] == "fake-identity"
        wait_for(lambda: leader.health()["rate_hz"] > 50, what="the leader's read rate")
        leader.set_calibration(None)
        assert leader.follower_targets() is None
        with pytest.raises(DynamixelError, match="read_once"):
            leader.read_once()
        fake = leader.remote_fake()
        assert fake.ids == leader.ids
    assert gone(pid) and leader.latest() is not None


def test_a_leader_fault_in_the_reader_process_reaches_error_with_its_reason():
    leader = leader_process()
    with leader:
        wait_for(lambda: leader.latest() is not None, what="a leader sample")
        leader.remote_fake().disconnect()  # the U2D2 pulled out, in the reader's process
        err = wait_for(leader.error, what="the leader's fatal error")
        assert "serial I/O failed" in str(err) and leader.health()["error"] == str(err)
        with pytest.raises(DynamixelError):
            leader.check()


def test_a_killed_reader_is_an_error_naming_the_device():
    stream = XelaStreamProcess(XelaConfig(), profile=PROFILE, fake=FAKE_XELA)
    with stream:
        os.kill(stream.reader_pid, signal.SIGKILL)
        err = wait_for(stream.error, what="the dead reader's error")
        assert "xela-reader process for the XELA stream" in str(err) and "killed by signal 9" in str(err)
        assert not stream.connected and stream.health()["error"] == str(err)


@pytest.mark.parametrize(
    ("device", "named"),
    [("xela", "XELA stream"), ("leader", "Dynamixel leader"), ("camera", 'camera-reader process for the camera "')],
)
def test_a_killed_reader_process_faults_the_episode_with_the_device_named(tmp_path, device, named, host_floor):
    cfg = RigConfig()
    if device == "camera":
        cfg.camera = CameraDevice(config=CameraConfig(width=160, height=120))
    rig = Rig(cfg.with_backend("fake"), task="pencil", condition=PENCIL).connect()
    try:
        pid = getattr(rig, device).reader_pid
        assert pid is not None
        settings = SessionSettings(
            episodes=1, episode_frames=200, baseline_s=0.2, fault_after_s=0.3, max_faults=1, quality=open_gate()
        )
        control = HeadlessControl(printer=lambda m: None)
        writer = DatasetWriter(tmp_path / "ds", "pencil", rig="fake", cameras=rig.camera_specs())
        with AsyncEpisodeWriter(writer) as aw:
            session = RecordingSession(rig, aw, get_task("pencil"), PENCIL, settings, control)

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
        if named not in reason:  # another stream's timing fault came first
            host_floor.excuse(f"the killed {device} reader was not what stopped the episode", reason)
        assert [r.status for r in results] == ["faulted"] and 3 <= results[0].frames < 200
        assert named in reason and "died (killed by signal 9)" in reason, reason
        assert any(named in m and "not saved" in m for m in control.messages)
        assert session.teleop.holding is not None  # the hand holds its pose
        assert gone(pid)
    finally:
        rig.disconnect()


ORPHAN = textwrap.dedent(
    """
    import os, sys
    sys.path.insert(0, {tests!r})
    import test_reader_process as t
    from tasa_data.drivers.xela.config import XelaConfig
    from tasa_data.drivers.xela.process import XelaStreamProcess
    if {device!r} == "xela":
        dev = XelaStreamProcess(XelaConfig(), profile=t.PROFILE, fake=t.FAKE_XELA)
    else:
        dev = t.leader_process()
    dev.connect()
    print(dev.reader_pid, flush=True)
    os.kill(os.getpid(), 9)  # the caller dies without a word to its reader
    """
)


@pytest.mark.parametrize("device", ["xela", "leader"])
def test_an_orphaned_reader_process_exits(device):
    code = ORPHAN.format(tests=os.path.dirname(__file__), device=device)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == -signal.SIGKILL, out.stderr
    pid = int(out.stdout.split()[0])
    wait_for(lambda: gone(pid), timeout=10.0, what=f"the orphaned {device} reader (pid {pid}) to exit")


def test_the_thread_readers_stay_available():
    cfg = RigConfig().with_backend("fake")
    cfg.reader_isolation = "thread"
    with Rig(cfg, task="self_touch") as rig:
        assert type(rig.xela) is XelaStream and type(rig.leader) is DynamixelLeader
        rig.wait_ready(10)
        assert rig.board is not None and rig.board.read("leader") is not None
    with pytest.raises(ValueError, match="reader_isolation"):
        RigConfig(reader_isolation="threads")


def test_a_reply_that_cannot_cross_the_pipe_comes_back_as_a_typed_error():
    """A reader (or the sim-world process) asked for a value holding a lambda answers with an error, not death."""
    from multiprocessing import Pipe

    from tasa_data.drivers.errors import DriverError
    from tasa_data.drivers.reader_process import _send_reply

    mine, theirs = Pipe()
    _send_reply(theirs, ("ok", {"predicate": lambda c: True}))
    status, err = mine.recv()
    assert status == "failed" and isinstance(err, DriverError)
    assert "cannot be sent to the recorder's process" in str(err)
    _send_reply(theirs, ("ok", [1, 2]))  # and the next reply goes through as before
    assert mine.recv() == ("ok", [1, 2])
