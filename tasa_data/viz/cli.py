"""`tasa-viz`: log one dataset episode to Rerun (joints, taxel heatmaps, 3-D force arrows, timing).

    tasa-viz --root=data/self_touch --episode=3                      # opens a viewer
    tasa-viz --root=data/self_touch --episode=3 --save=ep3.rrd       # headless: writes an .rrd
    tasa-viz --root=data/self_touch --episode=3 --policy.path=ckpt/selftouch   # + predicted self-touch, error

This is the layer that reads the dataset, runs the optional self-touch policy and builds the forward
kinematics (from tasa_data.sim.kinematics: the left Allegro model); the logger itself is only fed arrays.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tasa_data.cli import CliError, run_main
from tasa_data.hand import DEFAULT_PROFILE, HandProfile
from tasa_data.viz.geometry import FingerChains, TaxelFrames

log = logging.getLogger(__name__)


@dataclass
class PolicyRef:
    # Trained self-touch checkpoint folder (lerobot pretrained format); empty: no prediction.
    path: str = ""


@dataclass
class VizConfig:
    # Dataset root (a LeRobot v3.0 dataset written by tasa-data).
    root: str = ""
    # Episode index in the dataset.
    episode: int = 0
    # Self-touch policy: adds predicted self-touch and the error channel (RT - Self).
    policy: PolicyRef = field(default_factory=PolicyRef)
    # Write an .rrd file here instead of opening a viewer (works headless).
    save: str = ""
    # gRPC URL of a running viewer to send to (empty: spawn a local viewer unless --save).
    connect: str = ""
    # Forward kinematics for the 3-D arrows: "sim" (the left Allegro model) or "flat" (layouts side by side).
    kinematics: str = "sim"
    # Arrow length in metres per a.u. of taxel force.
    force_scale: float = 1e-4
    log_level: str = "INFO"


def kinematic_geometry(profile: HandProfile) -> tuple[TaxelFrames, FingerChains]:
    """Taxel frames and finger polylines from the simulator's left-Allegro forward kinematics."""
    from tasa_data.sim.kinematics import HandKinematics

    kin = HandKinematics(profile)
    cols = kin.finger_cols

    def taxel_frames(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        state = kin.fk(q)
        pos, normal, tx, ty = kin.taxels(state)
        rot = np.stack([tx[0], ty[0], normal[0]], axis=-1)  # columns: sensor x, y, z in the hand frame
        return pos[0], rot

    def finger_chains(q: np.ndarray) -> dict[str, np.ndarray]:
        state = kin.fk(q)
        return {
            finger: np.concatenate([state.joint_pos[0, cols[f]], state.tip_pos[0, f][None]], axis=0)
            for f, finger in enumerate(kin.fingers)
        }

    return taxel_frames, finger_chains


def episode_frames(arrays, k: int) -> dict[str, np.ndarray]:
    """Frames of the k-th loaded episode keyed like the dataset contract."""
    sl = arrays.episode_slice(k)
    frames = {
        "observation.state": arrays.state[sl],
        "observation.tactile": arrays.tactile[sl],
        "action": arrays.action[sl],
    }
    for key, col in arrays.timing.items():
        frames[key] = col[sl]
    return frames


def log_dataset_episode(cfg: VizConfig) -> Path | None:
    """Load the episode, build geometry and the optional prediction, and log it; returns the .rrd path if saved."""
    import rerun as rr

    from tasa_data.datasets.loading import DatasetLoadError, load_episodes
    from tasa_data.datasets.sidecar import load_ground_truth
    from tasa_data.viz.blueprint import episode_blueprint
    from tasa_data.viz.logger import EpisodeLogger

    if not cfg.root:
        raise CliError("--root is required: the dataset folder to read")
    try:
        arrays = load_episodes(cfg.root, split=None, episodes=[cfg.episode])
    except DatasetLoadError as e:
        raise CliError(str(e)) from None
    profile = arrays.profile() or DEFAULT_PROFILE
    if arrays.n_tactile != profile.n_tactile:
        raise CliError(
            f"{cfg.root} holds {arrays.n_tactile} tactile values per frame but its hand profile expects "
            f"{profile.n_tactile}: check meta/tasa/dataset.json"
        )
    frames = episode_frames(arrays, 0)
    fps = float(arrays.info.get("fps", 10))
    selftouch = None
    if cfg.policy.path:
        from tasa_data.evaluation.selftouch_eval import predict_selftouch_for_arrays

        selftouch = predict_selftouch_for_arrays(cfg.policy.path, frames["observation.state"], frames["action"])
    contact = None
    gt = load_ground_truth(cfg.root, cfg.episode)
    if gt:
        from tasa_data.evaluation.metrics import MetricsInputError, contact_mask_from_ground_truth

        try:
            contact = contact_mask_from_ground_truth(gt, profile, frames["observation.state"].shape[0])
        except MetricsInputError as e:
            log.warning("ground truth of episode %d not shown: %s", cfg.episode, e)
    if cfg.kinematics == "sim":
        taxel_frames, chains = kinematic_geometry(profile)
    elif cfg.kinematics == "flat":
        taxel_frames, chains = None, None
    else:
        raise CliError(f"--kinematics={cfg.kinematics!r}: choose sim or flat")

    rec = rr.RecordingStream("tasa_viz", recording_id=f"{Path(cfg.root).name}-episode-{cfg.episode}")
    blueprint = episode_blueprint(profile, with_selftouch=selftouch is not None)
    if cfg.save:
        Path(cfg.save).parent.mkdir(parents=True, exist_ok=True)
        rec.save(cfg.save, default_blueprint=blueprint)
    elif cfg.connect:
        rec.connect_grpc(cfg.connect, default_blueprint=blueprint)
    else:
        rec.spawn(default_blueprint=blueprint)
    logger = EpisodeLogger(rec, profile, taxel_frames, chains, force_scale=cfg.force_scale)
    n = logger.log_episode(frames, fps, selftouch=selftouch, contact=contact)
    rec.flush()
    rec.disconnect()  # writes the .rrd footer
    log.info("logged episode %d of %s (%d frames)%s", cfg.episode, cfg.root, n, f" to {cfg.save}" if cfg.save else "")
    return Path(cfg.save) if cfg.save else None


def _main(cfg: VizConfig) -> int:
    path = log_dataset_episode(cfg)
    if path is not None:
        print(f"wrote {path}  (open with: rerun {path})")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(_main, VizConfig, "tasa-viz", argv)


if __name__ == "__main__":
    raise SystemExit(main())
