"""Small synthetic TaSA datasets for the policy and training tests (and the training benchmark).

Self-touch: smooth joint trajectories inside the hand's limits, the measured joints lagging the command,
and tactile a smooth nonlinear function of (q_t, command): so a self-touch FCN can learn it and beat the
mean predictor. Written as a real LeRobot v3.0 dataset with the toolkit's sidecar.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tasa_data.datasets import sidecar
from tasa_data.hand import DEFAULT_PROFILE, HandProfile, timing_key


def synthetic_episode(
    length: int, rng: np.random.Generator, profile: HandProfile = DEFAULT_PROFILE, mixing: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """One episode: command = sum of slow sinusoids in the limits; q follows it one tick late; tactile f(q, cmd)."""
    n = profile.n_joints
    lo, hi = profile.joint_limits[:, 0], profile.joint_limits[:, 1]
    t = np.arange(length + 1)[:, None] / 10.0
    freq = rng.uniform(0.05, 0.4, size=(3, n))
    phase = rng.uniform(0, 2 * np.pi, size=(3, n))
    wave = sum(np.sin(2 * np.pi * freq[k] * t + phase[k]) for k in range(3)) / 3.0
    cmd = lo + (hi - lo) * (0.5 + 0.45 * wave)
    # The PD loop tracks the target in force with a small lag and a static offset.
    action = cmd[:-1]  # action[t]: the target in force at tick t (sent just before the tick)
    q = 0.8 * action + 0.2 * np.vstack([action[:1], action[:-1]]) + 0.01 * rng.standard_normal((length, n))
    mixing = mixing if mixing is not None else default_mixing(profile)
    tactile = tactile_of(q, action, mixing)  # the pairing "prev": (q_t, action[t])
    return {
        "observation.state": q.astype(np.float32),
        "observation.tactile": tactile.astype(np.float32),
        "action": action.astype(np.float32),
    }


def default_mixing(profile: HandProfile = DEFAULT_PROFILE, seed: int = 1234) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.standard_normal((2 * profile.n_joints, profile.n_tactile)) / np.sqrt(profile.n_joints)


def tactile_of(q: np.ndarray, cmd_in_force: np.ndarray, mixing: np.ndarray) -> np.ndarray:
    """Self-touch as a smooth function of the joints and the command in force: soft contact pressure."""
    x = np.concatenate([q, q - cmd_in_force], axis=1)
    z = x @ mixing
    return 40.0 * np.log1p(np.exp(3.0 * (z - 0.5)))


def write_dataset(
    root: Path,
    n_episodes: int = 8,
    length: int = 40,
    profile: HandProfile = DEFAULT_PROFILE,
    seed: int = 0,
    test_every: int = 4,
    task: str = "self_touch",
) -> Path:
    """A LeRobot v3.0 dataset of synthetic episodes with a sidecar; every `test_every`-th episode is test."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    mixing = default_mixing(profile)
    ds = LeRobotDataset.create(
        repo_id=f"local/{Path(root).name}",
        fps=10,
        features=profile.feature_spec(),
        root=root,
        robot_type="allegro_v4",
        use_videos=False,
    )
    task_string = "free index-thumb motion with self-touch"
    t0 = 1_000_000_000
    for e in range(n_episodes):
        ep = synthetic_episode(length, rng, profile, mixing)
        for i in range(length):
            frame = {k: v[i] for k, v in ep.items()}
            for stream in ("tick", "follower", "tactile", "action", "leader"):
                frame[timing_key(stream)] = np.asarray([t0 + i * 100_000_000], dtype=np.int64)
            frame["task"] = task_string
            ds.add_frame(frame)
        ds.save_episode()
        split = "test" if test_every and (e % test_every == test_every - 1) else "train"
        sidecar.append_episode(
            root, sidecar.EpisodeRecord(episode_index=e, task=task, split=split, rig="sim", length=length)
        )
    ds.finalize()
    sidecar.write_dataset_info(root, {"hand_profile": profile.to_dict(), "rig": "sim"})
    return Path(root)


def selftouch_checkpoint(root: Path, profile: HandProfile = DEFAULT_PROFILE, seed: int = 0) -> Path:
    """An (untrained) tasa_selftouch checkpoint with plausible statistics, for motion tests."""
    import torch

    from tasa_data.policies.configuration_tasa_selftouch import TasaSelftouchConfig
    from tasa_data.policies.modeling_tasa_selftouch import TasaSelftouchPolicy

    torch.manual_seed(seed)
    cfg = TasaSelftouchConfig(device="cpu", push_to_hub=False)
    cfg.set_profile(profile)
    lo, hi = profile.joint_limits[:, 0], profile.joint_limits[:, 1]
    stats = {
        "observation.state": {"min": lo, "max": hi},
        "action": {"min": lo, "max": hi},
        "observation.tactile": {"min": np.zeros(profile.n_tactile), "max": np.full(profile.n_tactile, 300.0)},
    }
    policy = TasaSelftouchPolicy(cfg, dataset_stats=stats)
    policy.save_pretrained(root)
    return Path(root)
