"""The 10 Hz clock in its own process, end to end: sessions on the fake and simulated rigs tick in the `tasa-tick`
process (or on a thread when asked, or when the Allegro PD loop is in-process), save exact-length episodes on
the absolute deadline grid, stop on faults with the reason, and leave no tick process or shared memory behind."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
from conftest import open_gate

from tasa_data.datasets import sidecar
from tasa_data.datasets.tasks import get_task
from tasa_data.datasets.writer import AsyncEpisodeWriter, DatasetWriter
from tasa_data.hand import DEFAULT_PROFILE, TIMING_STREAMS, timing_key
from tasa_data.recorders.board import shm_dir
from tasa_data.recorders.control import HeadlessControl
from tasa_data.recorders.rig import Rig
from tasa_data.recorders.rig_config import RigConfig
from tasa_data.recorders.rig_context import simrig_class
from tasa_data.recorders.session import TICK_ISOLATIONS, RecordingSession, SessionSettings
from tasa_data.recorders.sync import Synchronizer
from tasa_data.recorders.tick_process import ProcessSynchronizer

pytestmark = pytest.mark.e2e

PENCIL = {"diameter": 1.4, "angle": 10}  # a test cell of the catalogue
FRAMES = 10  # 1 s episodes
STREAMS = TIMING_STREAMS[1:]  # follower, tactile, action, leader: the streams with a sample time per frame
TICK_MODULE = "tasa_data.recorders.tick_process"
SHM_PREFIXES = ("tasa-board", "tasa-ticks")
needs_sim = pytest.mark.skipif(simrig_class() is None, reason="tasa_data.sim.SimRig not in the tree yet")


def wait_for(fn, timeout: float = 20.0, what: str = "condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = fn()
        if v:
            return v
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


def load(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root)


def our_shm_files() -> list[str]:
    """Board and tick-ring files this process created that are still visible in /dev/shm (the names carry the
    creator's pid, so other engineers' concurrent runs do not count)."""
    mine = tuple(f"{p}-{os.getpid()}-" for p in SHM_PREFIXES)
    return sorted(n for n in os.listdir(shm_dir()) if n.startswith(mine))


def tick_children() -> list[int]:
    """Pids of this process's live children running the tick process (from /proc: no psutil here)."""
    me, out = os.getpid(), []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            if ppid != me:
                continue
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmdline = f.read().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, IndexError, ValueError):
            continue  # exited while we looked
        if TICK_MODULE in cmdline:  # a zombie has an empty cmdline, so only running ones match
            out.append(int(entry))
    return out


class TappedSession(RecordingSession):
    """A session that keeps each episode's synchronizer and the ticks it emitted (with their read times)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.syncs: list[Synchronizer | ProcessSynchronizer] = []
        self.ticks: list[list[tuple[int, int, int, dict[str, int]]]] = []
        self.shm_during: list[list[str]] = []
        self.ended_ns = 0

    def run(self):
        try:
            return super().run()
        finally:
            self.ended_ns = time.monotonic_ns()

    def _synchronizer(self, on_tick):
        episode: list[tuple[int, int, int, dict[str, int]]] = []
        self.ticks.append(episode)

        def tap(tick) -> None:
            episode.append((tick.index, tick.tick_ns, tick.taken_ns, dict(tick.stamps)))
            if tick.index == 2:  # mid-episode: the board and the ring are mapped, their files already gone
                self.shm_during.append(our_shm_files())
            on_tick(tick)

        sync = super()._synchronizer(tap)
        self.syncs.append(sync)
        return sync


def connect(backend: str = "fake", task: str = "pencil", condition: dict | None = None, config=None) -> Rig:
    cfg = config or RigConfig().with_backend(backend)
    return Rig(cfg, task=task, condition=PENCIL if condition is None else condition).connect()


def record(rig: Rig, root, settings: SessionSettings, task: str = "pencil", condition: dict | None = None):
    """Run one session into a fresh dataset; (session, results, control) once everything is written."""
    control = HeadlessControl(printer=lambda m: None)
    condition = PENCIL if condition is None else condition
    with AsyncEpisodeWriter(DatasetWriter(root, task, rig=rig.kind)) as aw:
        session = TappedSession(rig, aw, get_task(task), condition, settings, control)
        results = session.run()
        assert aw.flush(60)
    return session, results, control


def assert_tick_processes_gone(session: TappedSession) -> None:
    for sync in session.syncs:
        if isinstance(sync, ProcessSynchronizer):
            assert sync._proc is not None and sync._proc.poll() is not None
            assert not sync.running
    assert tick_children() == []


def check_episodes(root, session: TappedSession, results, n_episodes: int, frames: int, fps: float = 10.0) -> None:
    """Exact-length episodes on the k/fps grid, every sample from before its frame was read, stock-loadable."""
    period_ns = round(1e9 / fps)
    assert [r.status for r in results] == ["saved"] * n_episodes
    assert [r.frames for r in results] == [frames] * n_episodes
    ds = load(root)
    assert ds.num_episodes == n_episodes and ds.num_frames == n_episodes * frames
    table = ds.hf_dataset.with_format("numpy")
    episode = np.asarray(table["episode_index"])
    records = sidecar.read_episodes(root)
    assert [r.episode_index for r in records] == list(range(n_episodes))
    for result, ticks, sync, r in zip(results, session.ticks, session.syncs, records, strict=True):
        assert result.episode_index == r.episode_index and r.length == frames
        # The sidecar's sync figures for this episode.
        assert r.sync["ticks"] == frames and r.sync["fps"] == fps
        for key in ("late_ticks", "missed_ticks", "lateness_ms_p99"):
            assert key in r.sync
        assert set(r.sync["stale"]) == set(STREAMS) and set(r.sync["age_ms"]) == set(STREAMS)
        # The ticks the clock emitted: exactly `frames`, on t0 + k * period, each read at or after its deadline.
        assert [t[0] for t in ticks] == list(range(frames))
        t0 = sync.t0_ns
        assert [t[1] for t in ticks] == [t0 + k * period_ns for k in range(frames)]
        # Every sample was measured before its frame's time (taken when the reads were done).
        for _, tick_ns, taken_ns, stamps in ticks:
            assert taken_ns >= tick_ns
            for stream in STREAMS:
                assert 0 < stamps[stream] <= taken_ns, (stream, stamps[stream], taken_ns)
        # What was saved is what the clock read.
        sel = episode == r.episode_index
        tick_col = np.asarray(table[timing_key("tick")])[sel].reshape(-1)
        assert np.all(np.diff(tick_col) == period_ns)
        assert tick_col.tolist() == [t[1] for t in ticks]
        for stream in STREAMS:
            stamp_col = np.asarray(table[timing_key(stream)])[sel].reshape(-1)
            assert stamp_col.tolist() == [t[3][stream] for t in ticks]
    state = np.stack(table["observation.state"])
    assert state.shape[1] == DEFAULT_PROFILE.n_joints and np.isfinite(state).all()


@pytest.mark.parametrize(
    ("backend", "isolation", "expected", "episodes"),
    [
        pytest.param("fake", "auto", ProcessSynchronizer, 2, id="fake-auto"),
        pytest.param("fake", "thread", Synchronizer, 1, id="fake-thread"),
        pytest.param("sim", "auto", ProcessSynchronizer, 1, id="sim-auto", marks=needs_sim),
    ],
)
def test_sessions_record_exact_episodes_with_the_chosen_clock(
    tmp_path, backend, isolation, expected, episodes, host_floor
):
    task, condition = ("pencil", PENCIL) if backend == "fake" else ("self_touch", {})
    settings = SessionSettings(
        quality=open_gate(), episodes=episodes, episode_frames=FRAMES, baseline_s=0.2, tick_isolation=isolation
    )
    rig = connect(backend, task, condition)
    try:
        root = tmp_path / "ds"
        session, results, _ = record(rig, root, settings, task, condition)
        if any(r.status != "saved" for r in results):
            host_floor.excuse(f"the {backend} rig's episodes did not save", [r.reason for r in results])
        # One new clock per episode (and tick process), of the kind asked for (ProcessSynchronizer is no
        # Synchronizer subclass, so the exact type tells them apart).
        assert len(session.syncs) == episodes and all(type(s) is expected for s in session.syncs)
        if expected is ProcessSynchronizer:
            assert len({s._proc.pid for s in session.syncs}) == episodes
        assert type(session._sync) is expected
        check_episodes(root, session, results, episodes, FRAMES)
        assert_tick_processes_gone(session)
    finally:
        rig.disconnect()


def test_the_rig_board_publishes_while_connected_and_leaves_no_shared_memory(tmp_path, host_floor):
    profile = DEFAULT_PROFILE
    rig = connect()
    try:
        board = rig.board
        assert board is not None
        shapes = {s.name: s.shape for s in board.slots}
        assert shapes["leader"] == (profile.n_joints,) and shapes["tactile"] == (profile.n_tactile,)
        first = dict(board.published)

        def grew() -> bool:
            return all(board.published[n] > first[n] + 5 for n in ("leader", "tactile"))

        wait_for(grew, what="the leader and XELA drivers to publish into the board")
        assert board.rejected["leader"] == 0 and board.rejected["tactile"] == 0
        value, ts = board.read("tactile")
        assert value.shape == (profile.n_tactile,) and 0 < ts <= time.monotonic_ns()
        assert our_shm_files() == []  # the board's memory is already unlinked while in use
        settings = SessionSettings(quality=open_gate(), episodes=1, episode_frames=6, baseline_s=0.2)
        session, results, _ = record(rig, tmp_path / "ds", settings)
        if [r.status for r in results] != ["saved"]:
            host_floor.excuse("the episode did not save", [r.reason for r in results])
        assert [r.status for r in results] == ["saved"] and type(session._sync) is ProcessSynchronizer
        assert session.shm_during == [[]]  # the ring too, mid-episode
        assert_tick_processes_gone(session)
    finally:
        rig.disconnect()
    assert rig.board is None
    assert our_shm_files() == []


@pytest.fixture
def thread_pd_rig():
    """A fake rig whose Allegro PD loop runs in the recorder's process: the hand has no shared state block."""
    cfg = RigConfig().with_backend("fake")
    cfg.allegro.config.pd_isolation = "thread"
    rig = connect(config=cfg)
    yield rig
    rig.disconnect()


def test_with_the_pd_loop_in_process_auto_ticks_on_a_thread_and_process_is_refused(tmp_path, thread_pd_rig, host_floor):
    rig = thread_pd_rig
    assert getattr(rig.hand, "shared_state", None) is None
    refused = SessionSettings(
        quality=open_gate(), episodes=1, episode_frames=6, baseline_s=0.2, tick_isolation="process"
    )
    with (
        AsyncEpisodeWriter(DatasetWriter(tmp_path / "refused", "pencil", rig="fake")) as aw,
        pytest.raises(ValueError, match="pd_isolation"),
    ):
        RecordingSession(rig, aw, get_task("pencil"), PENCIL, refused, HeadlessControl(printer=lambda m: None))
    settings = SessionSettings(quality=open_gate(), episodes=1, episode_frames=8, baseline_s=0.2, tick_isolation="auto")
    root = tmp_path / "ds"
    session, results, _ = record(rig, root, settings)
    if [r.status for r in results] != ["saved"]:
        host_floor.excuse("the episode did not save", [r.reason for r in results])
    assert type(session._sync) is Synchronizer
    check_episodes(root, session, results, 1, 8)
    assert tick_children() == []


def test_a_bad_tick_isolation_is_refused_with_the_valid_values():
    with pytest.raises(ValueError) as e:
        SessionSettings(tick_isolation="bogus")
    msg = str(e.value)
    assert "bogus" in msg and all(v in msg for v in TICK_ISOLATIONS)
    assert set(TICK_ISOLATIONS) == {"auto", "process", "thread"}


def _when_recording(session: TappedSession, after_ticks: int, action, timeout_s: float = 30.0) -> threading.Thread:
    """Run `action` once the episode has `after_ticks` frames judged (on a helper thread, as a device would fail)."""

    def watch():
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            sync = session._sync
            if sync is not None and sync.stats.ticks >= after_ticks:
                action(sync)
                return
            time.sleep(0.01)

    t = threading.Thread(target=watch, name="fault-injector", daemon=True)
    t.start()
    return t


@pytest.fixture
def fake_rig():
    rig = connect()
    yield rig
    rig.disconnect()


def test_a_stalled_xela_stream_stops_the_process_clocked_episode_with_the_reason(tmp_path, fake_rig, host_floor):
    root = tmp_path / "ds"
    settings = SessionSettings(
        quality=open_gate(), episodes=1, episode_frames=200, baseline_s=0.2, fault_after_s=0.3, max_faults=1
    )
    control = HeadlessControl(printer=lambda m: None)
    with AsyncEpisodeWriter(DatasetWriter(root, "pencil", rig="fake")) as aw:
        session = TappedSession(fake_rig, aw, get_task("pencil"), PENCIL, settings, control)
        t = _when_recording(session, 3, lambda sync: fake_rig.fakes["xela"].stall(30.0))
        results = session.run()
        t.join(5)
        assert aw.flush(60)
    reason = results[0].reason
    if "tactile" not in reason or results[0].frames < 3:  # another stream's timing fault came first
        host_floor.excuse("the XELA stall was not what stopped the episode", reason)
    assert type(session._sync) is ProcessSynchronizer
    assert [r.status for r in results] == ["faulted"]
    if "tactile" not in reason or results[0].frames < 3:  # another stream's timing fault came first
        host_floor.excuse("the XELA stall was not what stopped the episode", reason)
    assert "tactile" in reason and 3 <= results[0].frames < 200
    assert any("tactile" in m and "not saved" in m for m in control.messages)
    assert session.teleop.holding is not None  # the hand holds its pose after the fault
    assert sidecar.read_episodes(root) == [] and not list(root.rglob("*.parquet"))
    assert_tick_processes_gone(session)


def test_a_killed_tick_process_faults_the_episode_instead_of_hanging(tmp_path, fake_rig, host_floor):
    root = tmp_path / "ds"
    settings = SessionSettings(quality=open_gate(), episodes=1, episode_frames=200, baseline_s=0.2, max_faults=1)
    control = HeadlessControl(printer=lambda m: None)
    with AsyncEpisodeWriter(DatasetWriter(root, "pencil", rig="fake")) as aw:
        session = TappedSession(fake_rig, aw, get_task("pencil"), PENCIL, settings, control)
        t = _when_recording(session, 3, lambda sync: sync._proc.kill())
        results = session.run()
        t.join(5)
        assert aw.flush(60)
    assert [r.status for r in results] == ["faulted"]
    if "tick process" not in results[0].reason:  # another stream's timing fault came first
        host_floor.excuse("the killed tick process was not what stopped the episode", results[0].reason)
    assert "tick process" in results[0].reason and results[0].frames < 200
    assert sidecar.read_episodes(root) == []
    assert_tick_processes_gone(session)
    assert our_shm_files() == []
