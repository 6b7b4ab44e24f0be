"""The optional webcam: the fake camera, episodes recorded with a video feature that stock LeRobotDataset
decodes frame for frame, a stalled camera stopping the episode, resume refusals, and crash repair of videos."""

from __future__ import annotations

import itertools
import json
import threading
import time

import numpy as np
import pytest
from conftest import OPEN_GATE_ARGS, open_gate

from tasa_data.datasets import durable, sidecar, video
from tasa_data.datasets.check import check_dataset
from tasa_data.datasets.errors import DatasetWriterError
from tasa_data.datasets.info import dataset_info, format_info
from tasa_data.datasets.sidecar import CameraSpec, EpisodeRecord
from tasa_data.datasets.tasks import get_task
from tasa_data.datasets.writer import AsyncEpisodeWriter, DatasetWriter
from tasa_data.hand import DEFAULT_PROFILE, TIMING_STREAMS, timing_key
from tasa_data.recorders.camera import (
    CameraConfig,
    FakeCamera,
    OpenCVCameraAdapter,
    read_fake_counter,
    render_fake_frame,
)
from tasa_data.recorders.control import HeadlessControl
from tasa_data.recorders.record_cli import main as record_main
from tasa_data.recorders.rig import Rig
from tasa_data.recorders.rig_config import CameraDevice, RigConfig
from tasa_data.recorders.rig_context import RigError, simrig_class

PENCIL = {"diameter": 1.4, "angle": 10}
SMALL = CameraConfig(width=160, height=120)  # small frames keep the tests quick; the pattern survives h264
SPEC = SMALL.spec()
KEY = SPEC.feature_key


def wait_for(cond, timeout_s: float = 20.0, what: str = "condition") -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def load(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")


def decoded_counters(ds, key: str = KEY) -> list[int]:
    return [read_fake_counter(ds[i][key].numpy()) for i in range(ds.num_frames)]


def camera_frames(T: int, seed: int, spec: CameraSpec = SPEC, task_string: str = "insert a lead") -> dict:
    """Contract frames plus a camera whose frame k shows counter 100 * seed + k."""
    rng = np.random.default_rng(seed)
    p = DEFAULT_PROFILE
    tick = 10**12 + np.arange(T, dtype=np.int64) * 100_000_000
    frames = {
        "observation.state": rng.normal(size=(T, p.n_joints)).astype(np.float32),
        "observation.tactile": rng.normal(size=(T, p.n_tactile)).astype(np.float32),
        "action": rng.normal(size=(T, p.n_joints)).astype(np.float32),
        "task": task_string,
        spec.feature_key: [render_fake_frame(100 * seed + k, spec.height, spec.width) for k in range(T)],
        spec.timing_key: (tick - 5000).reshape(T, 1),
    }
    for i, s in enumerate(TIMING_STREAMS):
        frames[timing_key(s)] = (tick - i * 1000).reshape(T, 1)
    return frames


# ----- the fake camera -----
def test_fake_frames_carry_their_counter_and_the_camera_delivers_them_with_timestamps():
    for k in (0, 1, 77, 4095, 65535):
        assert read_fake_counter(render_fake_frame(k, 120, 160)) == k
    with FakeCamera(SMALL) as cam:
        wait_for(lambda: cam.latest() is not None and cam.latest().index >= 5, what="5 fake frames")
        seen = []
        while len(seen) < 4:
            f = cam.latest()
            if not seen or f.index != seen[-1].index:
                seen.append(f)
            time.sleep(0.005)
        health = cam.health()
    for f in seen:
        assert f.image.shape == (SMALL.height, SMALL.width, 3) and f.image.dtype == np.uint8
        assert read_fake_counter(f.image) == f.index
        assert np.array_equal(f.image, render_fake_frame(f.index, SMALL.height, SMALL.width))
        assert cam.timestamp_of(f.index) == f.timestamp_ns
    assert all(b.index > a.index and b.timestamp_ns > a.timestamp_ns for a, b in itertools.pairwise(seen))
    assert all(a.image is not b.image for a, b in itertools.pairwise(seen))  # a new array per frame
    assert health["frames"] >= 5 and health["rate_hz"] > 0 and health["error"] is None


def test_a_stalled_fake_camera_delivers_nothing_until_the_stall_ends(host_floor):
    with FakeCamera(SMALL) as cam:
        wait_for(lambda: cam.latest() is not None)
        t0 = time.monotonic()
        cam.stall(0.5)
        time.sleep(0.1)  # a frame in flight may still land
        stalled = cam.latest().index
        time.sleep(0.2)
        after, slept = cam.latest().index, time.monotonic() - t0
        if after != stalled and slept >= 0.5:  # the 0.3 s of sleeps outlasted the stall: the host held us up
            host_floor.excuse("a frame came after the stall", f"the test fell behind: {slept:.2f} s of a 0.5 s stall")
        assert after == stalled
        wait_for(lambda: cam.latest().index > stalled, what="frames after the stall")


class _StubLerobotCamera:
    """Stands in for lerobot's OpenCVCamera at the adapter's seam (connect / async_read / disconnect)."""

    def __init__(self, shape=(120, 160, 3), fail_connect: Exception | None = None):
        self.shape, self.fail_connect, self.n, self.disconnected = shape, fail_connect, 0, False

    def connect(self, warmup: bool = True):
        if self.fail_connect is not None:
            raise self.fail_connect

    def async_read(self, timeout_ms: float = 200):
        time.sleep(0.01)
        self.n += 1
        return np.full(self.shape, self.n % 256, dtype=np.uint8)

    def disconnect(self):
        self.disconnected = True


def test_the_lerobot_camera_adapter_keeps_the_latest_frame_and_checks_its_size():
    stub = _StubLerobotCamera()
    with OpenCVCameraAdapter(SMALL, camera=stub) as cam:
        wait_for(lambda: cam.latest() is not None and cam.latest().index >= 3)
        f = cam.latest()
        assert f.image.shape == (120, 160, 3) and f.timestamp_ns <= time.monotonic_ns()
        assert cam.error() is None
    assert stub.disconnected
    wrong = OpenCVCameraAdapter(SMALL, camera=_StubLerobotCamera(shape=(480, 640, 3))).connect()
    try:
        wait_for(lambda: wrong.error() is not None)
        assert "(480, 640, 3)" in str(wrong.error()) and "width/height" in str(wrong.error())
    finally:
        wrong.disconnect()


def test_a_camera_that_does_not_open_stops_the_rig_naming_its_path():
    cfg = RigConfig().with_backend("fake")
    cfg.camera = CameraDevice(backend="real", config=CameraConfig(index_or_path="/dev/tasa-no-such-camera", warmup_s=0))
    with pytest.raises(RigError) as e:
        Rig(cfg, task="pencil", condition=PENCIL).connect()
    msg = str(e.value)
    assert "camera" in msg and "/dev/tasa-no-such-camera" in msg and "lerobot-find-cameras" in msg


# ----- recording with a camera -----
def _camera_rig_config(backend: str) -> RigConfig:
    cfg = RigConfig()
    cfg.camera = CameraDevice(config=CameraConfig(width=SMALL.width, height=SMALL.height))
    return cfg.with_backend(backend)


@pytest.mark.e2e
@pytest.mark.skipif(simrig_class() is None, reason="tasa_data.sim.SimRig not in the tree")
def test_sim_rig_recording_with_a_camera_decodes_the_frame_taken_at_each_tick(tmp_path, host_floor):
    from tasa_data.recorders.session import RecordingSession, SessionSettings

    root = tmp_path / "st"
    frames = 20
    settings = SessionSettings(episodes=2, episode_frames=frames, baseline_s=0.2, quality=open_gate())
    with Rig(_camera_rig_config("sim"), task="self_touch") as rig:
        cam = rig.fakes["camera"]
        dw = DatasetWriter(root, "self_touch", rig="sim", cameras=rig.camera_specs())
        with AsyncEpisodeWriter(dw) as aw:
            results = RecordingSession(
                rig, aw, get_task("self_touch"), {}, settings, HeadlessControl(printer=lambda m: None)
            ).run()
            assert aw.flush(120) and not aw.errors
        if [r.status for r in results] != ["saved", "saved"]:
            host_floor.excuse("the simulated rig's episodes did not save", [r.reason for r in results])
        assert [r.status for r in results] == ["saved", "saved"], [r.reason for r in results]
        ds = load(root)
        assert ds.num_episodes == 2 and ds.num_frames == 2 * frames
        assert ds.features[KEY]["dtype"] == "video" and ds.features[KEY]["shape"] == (SPEC.height, SPEC.width, 3)
        assert ds.features[KEY]["names"] == ["height", "width", "channels"]
        stamps = np.asarray(ds.hf_dataset.with_format("numpy")[SPEC.timing_key]).reshape(-1)
        for i in range(ds.num_frames):
            img = ds[i][KEY]
            assert tuple(img.shape) == (3, SPEC.height, SPEC.width)
            counter = read_fake_counter(img.numpy())
            # The decoded frame k is the fake's frame the tick kept: same arrival time, same picture.
            assert cam.timestamp_of(counter) == int(stamps[i]), f"frame {i}: counter {counter}"
            expected = cam.render(counter).astype(np.float32) / 255.0
            assert np.abs(img.numpy().transpose(1, 2, 0) - expected).mean() < 0.05
    records = sidecar.read_episodes(root)
    assert all(r.sync["ticks"] == frames and SPEC.stream in r.sync["stale"] for r in records)
    report = check_dataset(root)
    assert report.ok, report.problems
    assert f"camera: {KEY} {SPEC.width}x{SPEC.height} video (h264" in format_info(dataset_info(root))


@pytest.mark.e2e
def test_record_cli_turns_the_fake_camera_on_and_resume_refuses_a_camera_mismatch(tmp_path, capsys, host_floor):
    root = tmp_path / "pencil"
    args = ["--rig", "fake", "--task", "pencil", "--condition.diameter=1.4", "--condition.angle=10"]
    args += ["--episodes", "1", "--episode_s", "1.0", "--headless", "true", "--baseline_s", "0.2"]
    args += ["--root", str(root), "--log_level", "WARNING"]
    cam_args = ["--devices.camera.backend=fake", "--devices.camera.config.width=160"]
    cam_args += ["--devices.camera.config.height=120"]
    rc = record_main(args + cam_args + list(OPEN_GATE_ARGS))
    if rc != 0:
        host_floor.excuse(f"tasa-record exited {rc}", capsys.readouterr().err)
    assert rc == 0
    ds = load(root)
    assert ds.num_frames == 10 and tuple(ds[9][KEY].shape) == (3, 120, 160)
    assert check_dataset(root).ok
    capsys.readouterr()
    assert record_main(args) == 2  # the same dataset without the camera
    err = capsys.readouterr().err
    assert "camera" in err and KEY in err and "another --root" in err
    assert load(root).num_episodes == 1


@pytest.mark.e2e
def test_a_stalled_camera_stops_the_episode_with_a_reason_naming_the_camera(tmp_path, host_floor):
    from tasa_data.recorders.session import RecordingSession, SessionSettings

    settings = SessionSettings(
        episodes=1, episode_frames=200, baseline_s=0.2, fault_after_s=0.3, max_faults=1, quality=open_gate()
    )
    control = HeadlessControl(printer=lambda m: None)
    with Rig(_camera_rig_config("fake"), task="pencil", condition=PENCIL) as rig:
        dw = DatasetWriter(tmp_path / "ds", "pencil", rig="fake", cameras=rig.camera_specs())
        with AsyncEpisodeWriter(dw) as aw:
            session = RecordingSession(rig, aw, get_task("pencil"), PENCIL, settings, control)

            def stall_after_3_ticks():
                wait_for(lambda: session._sync is not None and session._sync.stats.ticks >= 3)
                rig.fakes["camera"].stall(30.0)

            t = threading.Thread(target=stall_after_3_ticks, name="fault-injector", daemon=True)
            t.start()
            results = session.run()
            t.join(5)
            assert aw.flush(60)
    assert [r.status for r in results] == ["faulted"] and results[0].frames < 200
    if SPEC.stream not in results[0].reason:  # another stream's timing fault came first
        host_floor.excuse("the camera stall was not what stopped the episode", results[0].reason)
    assert SPEC.stream in results[0].reason and "stale" in results[0].reason
    assert any(SPEC.stream in m and "not saved" in m for m in control.messages)
    assert DatasetWriter(tmp_path / "ds", "pencil", cameras=[SPEC]).num_episodes == 0


# ----- the writer: resume, crash repair, check -----
def test_resume_refuses_a_camera_dataset_without_the_camera_and_vice_versa(tmp_path):
    with DatasetWriter(tmp_path / "cam", "pencil", cameras=[SPEC]):
        pass
    with pytest.raises(DatasetWriterError, match="asked none"):
        DatasetWriter(tmp_path / "cam", "pencil").open()
    with DatasetWriter(tmp_path / "plain", "pencil"):
        pass
    with pytest.raises(DatasetWriterError, match="no camera"):
        DatasetWriter(tmp_path / "plain", "pencil", cameras=[SPEC]).open()
    bigger = CameraSpec(height=240, width=320)
    with pytest.raises(DatasetWriterError, match=KEY):
        DatasetWriter(tmp_path / "cam", "pencil", cameras=[bigger]).open()


class _Killed(BaseException):
    """Stands in for SIGKILL: nothing after it runs."""


@pytest.mark.parametrize("episode", [0, 1])
def test_a_kill_between_the_video_publish_and_the_commit_is_repaired(tmp_path, monkeypatch, episode):
    root = tmp_path / "ds"
    with DatasetWriter(root, "pencil", cameras=[SPEC]) as w:
        for i in range(episode):
            w.write_episode(camera_frames(6, seed=i), EpisodeRecord(0, "pencil", dict(PENCIL)))
    w = DatasetWriter(root, "pencil", cameras=[SPEC]).open()
    real_publish = durable.publish
    published = []

    def publish(tmp, path):
        if "episodes" in path.parts and path.suffix == ".parquet":  # the commit point
            raise _Killed("killed before the episodes-metadata commit")
        real_publish(tmp, path)
        published.append(path)

    monkeypatch.setattr(durable, "publish", publish)
    with pytest.raises(_Killed):
        w.write_episode(camera_frames(8, seed=5), EpisodeRecord(0, "pencil", dict(PENCIL)))
    monkeypatch.undo()
    w._release_lock()
    assert any(p.suffix == ".mp4" for p in published)  # the video was in place, its episode not committed
    stray = root / "videos" / f"{durable.STAGING_PREFIX}999-encode" / "tmpx"
    stray.mkdir(parents=True)  # an encoder folder of a session killed while encoding
    (stray / "partial.mp4").write_bytes(b"\0" * 10)

    with DatasetWriter(root, "pencil", cameras=[SPEC]) as w2:
        report = w2.last_repair
        assert report.replayed == [episode] and any(q.endswith(".mp4") for q in report.quarantined)
        assert not stray.exists()
        w2.write_episode(camera_frames(4, seed=7), EpisodeRecord(0, "pencil", dict(PENCIL)))
    ds = load(root)
    expected = [100 * i + k for i in range(episode) for k in range(6)]
    expected += [500 + k for k in range(8)] + [700 + k for k in range(4)]
    assert ds.num_episodes == episode + 2 and decoded_counters(ds) == expected
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"][KEY]["info"]["video.codec"] == "h264"
    assert check_dataset(root).ok


def test_check_finds_a_missing_or_short_video(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter(root, "pencil", cameras=[SPEC]) as w:
        for i in range(2):
            w.write_episode(camera_frames(5, seed=i), EpisodeRecord(0, "pencil", dict(PENCIL)))
    assert check_dataset(root).ok
    videos = sorted((root / "videos" / KEY).rglob("*.mp4"))
    short = tmp_path / "short.mp4"
    video.encode_episode_video(np.stack(camera_frames(3, seed=9)[KEY]), short.parent / KEY / "c" / short.name, 10, SPEC)
    (short.parent / KEY / "c" / short.name).replace(videos[1])
    report = check_dataset(root)
    assert any("episode 1" in p and "3 frames" in p for p in report.problems), report.problems
    videos[0].unlink()
    report = check_dataset(root)
    assert not report.ok
    assert any(KEY in p and ("missing" in p or "does not load" in p) for p in report.problems), report.problems
