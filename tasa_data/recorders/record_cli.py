"""`tasa-record`: teleoperate the hand and record episodes of one task and condition into a LeRobot dataset.

    tasa-record --task pencil --condition.diameter=0.7 --condition.angle=-20 --episodes 10 --root data/pencil
    tasa-record --rig real --config_path rig.yaml --task self_touch --episodes 20 --root data/self_touch
    tasa-record --rig sim --task self_touch --episodes 3 --episode_s 5 --headless true --root demo-out/st
    tasa-record --rig sim --devices.camera.backend=sim --headless true --root demo-out/st_cam   # + fake webcam

The split comes from the task catalogue (a condition not in it is refused, with the valid values). An
existing dataset is resumed (and repaired first if the last session was killed). Every saved episode is
durable as soon as it is saved; a crash loses at most the episode in progress.
"""

from __future__ import annotations

import gc
import logging
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tasa_data.cli import CliError, run_main
from tasa_data.datasets.tasks import UnknownConditionError, get_task
from tasa_data.hand import get_profile
from tasa_data.recorders.quality import QualityBounds
from tasa_data.recorders.rig import Rig
from tasa_data.recorders.rig_config import RIG_KINDS, RigConfig, StreamBounds
from tasa_data.recorders.rig_context import RigError

log = logging.getLogger(__name__)
# A day at 100 Hz: longer episodes are a typo, and the episode buffer is preallocated from this count.
MAX_EPISODE_FRAMES = 24 * 3600 * 100


@dataclass
class RecordConfig:
    """Record teleoperated episodes of one task and condition."""

    # Task from the catalogue: self_touch, pencil, coin, clip.
    task: str = "self_touch"
    # Condition values, e.g. --condition.diameter=0.7 --condition.angle=-20 (pencil); none for self_touch.
    condition: dict[str, Any] = field(default_factory=dict)
    # Episodes to save in this session (discarded and faulted attempts do not count).
    episodes: int = 1
    # Dataset folder; an existing dataset of the same task is resumed.
    root: str = "data/recording"
    # LeRobot repo id stored in the dataset (default local/<folder name>).
    repo_id: str | None = None
    # Upload the dataset to the Hugging Face Hub as --repo_id after the session (opt-in; off by default).
    push_to_hub: bool = False
    # With --push_to_hub: make the Hub repo private.
    private: bool = True
    # At the end of the session, rewrite the dataset's per-episode files into lerobot's chunked layout
    # (`tasa-dataset compact`, crash-safe; docs/datasets.md). --compact=false keeps one file per episode.
    compact: bool = True
    # Which rig: real (devices from the rig config), sim (simulated world) or fake (wire fakes, no world).
    rig: str = "sim"
    # Per-device backend and driver config; usually from --config_path rig.yaml (see docs/recording.md).
    # A webcam is recorded when devices.camera is given (e.g. --devices.camera.backend=fake for a quick try).
    devices: RigConfig = field(default_factory=RigConfig)
    # Hand profile: default (index + thumb) or four_finger.
    profile: str = "default"
    # Frame rate of the dataset (Hz).
    fps: int = 10
    # Episode length in seconds; None uses the task's default (episode_steps / fps).
    episode_s: float | None = None
    # Fixed-length episodes without the keyboard (scripts, tests); otherwise keys control each episode.
    headless: bool = False
    # Headless: seconds to wait between episodes (time to reset objects).
    pause_s: float = 0.0
    # Tactile baseline capture before each episode (s), fingers free.
    baseline_s: float = 1.0
    # Ask success/failure after each episode (evaluation runs); headless takes the simulator's verdict.
    label_outcomes: bool = False
    # Keep faulted episodes, marked in the sidecar (extra.fault), instead of dropping them.
    keep_faulted: bool = False
    # The quality gate: a finished episode with a stream stale at more than --quality.max_stale_pct of its
    # ticks (5 percent), or whose sample age p99 is over --quality.max_age_periods (3) of the stream's periods, is
    # faulted with the figures (docs/recording.md); --quality.periods_ms.<stream> sets a stream's period (ms).
    quality: QualityBounds = field(default_factory=QualityBounds)
    # Keep such degraded episodes instead, marked in the sidecar (sync.quality, extra.degraded).
    keep_degraded: bool = False
    # Faulted attempts in a row before the session stops.
    max_faults: int = 3
    # A stream's sample older than its bound counts as stale (s).
    bounds: StreamBounds = field(default_factory=StreamBounds)
    # A stream stale for longer than this stops the episode (s).
    fault_after_s: float = 0.5
    # Lateness above which a tick counts as late (s).
    late_after_s: float = 0.005
    # Stream to Rerun live (joints, tactile heatmaps, stream health).
    display: bool = False
    # With --display: write the live stream to this .rrd instead of spawning a viewer.
    display_save: str | None = None
    # Seed of the simulated world / fake operator (each attempt adds its number).
    seed: int = 0
    # Progress line period (s).
    progress_every_s: float = 1.0
    # SCHED_FIFO priority of the 10 Hz tick (its own process by default, see --tick_isolation; a thread with
    # --tick_isolation=thread). Linux; needs root, CAP_SYS_NICE or an rtprio limit; below the Allegro PD
    # loop's 50. Where it is not permitted the tick runs normally. 0 keeps normal scheduling.
    realtime_priority: int = 40
    # Where the 10 Hz clock runs: "auto" (its own process when the rig's streams are in shared memory, as on
    # the real, fake and sim rigs), "process" (insist on it), "thread" (a thread of the recorder).
    tick_isolation: str = "auto"
    log_level: str = "INFO"


def _plan(cfg: RecordConfig):
    try:
        task = get_task(cfg.task)
        condition = task.validate(cfg.condition)
    except UnknownConditionError as e:
        raise CliError(str(e)) from None
    if cfg.rig not in RIG_KINDS:
        raise CliError(f"--rig {cfg.rig!r} is not one of {', '.join(RIG_KINDS)}")
    if cfg.episodes < 1:
        raise CliError(f"--episodes must be at least 1, got {cfg.episodes}")
    root = Path(cfg.root)
    if root.exists() and not root.is_dir():
        raise CliError(f"--root {root} is a file, not a dataset folder: give a new folder or an existing dataset")
    blocking = next((p for p in root.parents if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        raise CliError(f"--root {root}: {blocking} is a file, not a folder: check the path")
    if cfg.fps <= 0:
        raise CliError(f"--fps must be positive, got {cfg.fps}")
    seconds = cfg.episode_s if cfg.episode_s is not None else task.episode_steps / cfg.fps
    if not math.isfinite(seconds) or seconds <= 0 or not math.isfinite(cfg.fps):
        raise CliError(f"--episode_s must be a positive number of seconds, got {cfg.episode_s}")
    if seconds * cfg.fps > MAX_EPISODE_FRAMES:
        raise CliError(f"--episode_s {cfg.episode_s} at {cfg.fps} Hz is over {MAX_EPISODE_FRAMES} frames per episode")
    frames = round(seconds * cfg.fps)
    if frames < 1:
        raise CliError(f"--episode_s {cfg.episode_s} gives no frame at {cfg.fps} Hz")
    try:
        profile = get_profile(cfg.profile)
        cfg.quality.validate()
    except ValueError as e:
        raise CliError(str(e)) from None
    return task, condition, frames, profile


def record(cfg: RecordConfig) -> int:
    from tasa_data.datasets.errors import DatasetWriterError
    from tasa_data.datasets.writer import AsyncEpisodeWriter, DatasetWriter
    from tasa_data.recorders.control import HeadlessControl, KeyboardControl
    from tasa_data.recorders.session import RecordingSession, SessionSettings

    task, condition, frames, profile = _plan(cfg)
    if cfg.push_to_hub and (not cfg.repo_id or cfg.repo_id.startswith("local/")):
        raise CliError("--push_to_hub needs --repo_id=user/name (the Hub dataset to create or update)")
    devices = cfg.devices
    if cfg.rig in ("sim", "fake"):
        devices.with_backend(cfg.rig)
    split = task.split(condition) if task.axes else "by episode"
    print(
        f"tasa-record: {task.name} {task.condition_label(condition)} (split {split}), {cfg.episodes} episodes of "
        f"{frames} frames at {cfg.fps} Hz on the {cfg.rig} rig -> {cfg.root}",
        file=sys.stderr,
        flush=True,
    )
    cameras = devices.camera_specs()
    if devices.camera is not None:
        from tasa_data.recorders.camera import CameraError

        try:
            devices.camera.config.validate()
        except CameraError as e:
            raise CliError(str(e)) from None
        cam = devices.camera.config
        print(
            f"tasa-record: camera {cam.name!r} ({devices.camera.backend}) {cam.width}x{cam.height} at {cam.fps} fps "
            f"-> observation.images.{cam.name}, {cam.codec}",
            file=sys.stderr,
            flush=True,
        )
    writer = DatasetWriter(
        Path(cfg.root),
        task.name,
        fps=cfg.fps,
        profile=profile,
        rig=cfg.rig,
        repo_id=cfg.repo_id,
        cameras=cameras,
    )
    try:
        writer.open()
    except DatasetWriterError as e:
        raise CliError(str(e)) from None
    if writer.last_repair is not None and writer.last_repair.changed:
        print(f"tasa-record: repaired after the last session: {writer.last_repair}", file=sys.stderr)
    start_episodes = writer.num_episodes
    settings = SessionSettings(
        episodes=cfg.episodes,
        episode_frames=frames,
        fps=cfg.fps,
        baseline_s=cfg.baseline_s,
        bounds=cfg.bounds,
        fault_after_s=cfg.fault_after_s,
        late_after_s=cfg.late_after_s,
        label_outcomes=cfg.label_outcomes,
        keep_faulted=cfg.keep_faulted,
        quality=cfg.quality,
        keep_degraded=cfg.keep_degraded,
        max_faults=cfg.max_faults,
        progress_every_s=cfg.progress_every_s,
        seed=cfg.seed,
        realtime_priority=cfg.realtime_priority,
        tick_isolation=cfg.tick_isolation,
    )

    def on_saved(index, record):
        print(f"tasa-record: saved episode {index} ({record.length} frames, split {record.split})", file=sys.stderr)

    display = None
    async_writer = AsyncEpisodeWriter(writer, on_saved=on_saved)
    control = None
    try:
        async_writer.start()
        # The display (rerun) is opened before the devices connect: its import holds the GIL for a while.
        if cfg.display:
            display = _open_display(profile, cfg)
        # One full garbage collection now, while no device needs the GIL: the session's episode boundaries
        # then only collect what each episode allocated (RecordingSession._settle_heap).
        gc.collect()
        rig = Rig(devices, profile=profile, task=task.name, condition=condition, seed=cfg.seed)
        try:
            rig.connect()
        except (RigError, Exception) as e:
            if display is not None:
                display.close()
            raise CliError(f"rig did not start: {e}") from None
        try:
            control = HeadlessControl(pause_s=cfg.pause_s) if cfg.headless else KeyboardControl().start()
            session = RecordingSession(rig, async_writer, task, condition, settings, control, display)
            results = session.run()
        finally:
            rig.disconnect()
            if control is not None and hasattr(control, "close"):
                control.close()
            if display is not None:
                display.close()
        async_writer.flush()
    finally:
        async_writer.close()
    saved = writer.num_episodes - start_episodes
    faulted = [r for r in results if r.status == "faulted"]
    print(
        f"tasa-record: {saved} episodes saved this session, {writer.num_episodes} in {cfg.root}; "
        f"{len(faulted)} faulted, {sum(r.status == 'discarded' for r in results)} discarded",
        file=sys.stderr,
    )
    if cfg.compact and saved and not async_writer.errors:
        _compact(cfg.root)
    if async_writer.errors:
        raise CliError(f"{len(async_writer.errors)} episodes could not be saved: {async_writer.errors[0]}")
    if saved < cfg.episodes and faulted:
        raise CliError(f"stopped after {saved}/{cfg.episodes} episodes: {faulted[-1].reason}")
    if cfg.push_to_hub:
        from tasa_data.datasets.hub import HubPushError, push_dataset

        try:
            push_dataset(cfg.root, cfg.repo_id or "", private=cfg.private)
        except HubPushError as e:
            raise CliError(str(e)) from None
    return 0


def _compact(root: str) -> None:
    """Compact the session's dataset; a failure leaves it as recorded (every episode is saved) and is reported."""
    from tasa_data.datasets.atomic import DatasetEditError
    from tasa_data.datasets.compact import compact_dataset

    try:
        compact_dataset(root, report=lambda line: print(f"tasa-record: {line}", file=sys.stderr))
    except DatasetEditError as e:
        print(f"tasa-record: not compacted ({e}); run `tasa-dataset compact --root {root}` later", file=sys.stderr)


def _open_display(profile, cfg: RecordConfig):
    try:
        from tasa_data.viz.live import LiveDisplay
    except ImportError as e:
        log.warning("--display: live display not available (%s); recording without it", e)
        return None
    return LiveDisplay(profile, spawn=cfg.display_save is None, save_path=cfg.display_save)


def main(argv: list[str] | None = None) -> int:
    return run_main(record, RecordConfig, "tasa-record", argv, dict_fields=("condition",))


if __name__ == "__main__":
    sys.exit(main())
