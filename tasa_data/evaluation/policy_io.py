"""Trained TaSA checkpoints as plain numpy functions for evaluation and rollouts (GPU when there is one).

- `load_selftouch_predictor(path)`: (state (T, n), action (T, n)) -> s_hat (T, n_tactile) in a.u., the
  command paired with q_t as the checkpoint's `pairing` says (`prev`: action[t], `same`: action[t+1]);
- `load_motion_controller(path)`: a closed-loop controller `(q, tactile) -> q_cmd` with `reset()`, run
  through the checkpoint's own lerobot pre/post-processors; `step_batch` drives B trials in one call.

torch and lerobot are imported here lazily, never at `import tasa_data`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


class PolicyLoadError(ValueError):
    """A checkpoint folder that cannot be loaded as the kind of policy asked for."""


def torch_device() -> Any:
    import torch

    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def load_pretrained(path: str | Path, expect: tuple[str, ...] = ()) -> Any:
    """A TaSA lerobot policy from a checkpoint folder (config.json + model.safetensors), in eval mode."""
    # Importing the configuration modules registers the plugin policy types with lerobot.
    import tasa_data.policies.configuration_tasa_motion
    import tasa_data.policies.configuration_tasa_selftouch  # noqa: F401

    path = Path(path)
    if not (path / "config.json").exists():
        # lerobot-train writes checkpoints/<step>/pretrained_model; accept the run folder too.
        nested = sorted(path.glob("checkpoints/*/pretrained_model/config.json")) or sorted(
            path.glob("pretrained_model/config.json")
        )
        if not nested:
            raise PolicyLoadError(f"{path} holds no config.json: pass the checkpoint's pretrained_model folder")
        path = nested[-1].parent
    from lerobot.policies.factory import get_policy_class

    from tasa_data.policies.checkpoints import load_config

    cfg = load_config(path)
    if expect and cfg.type not in expect:
        raise PolicyLoadError(f"{path} is a {cfg.type!r} checkpoint; expected {' or '.join(expect)}")
    device = torch_device()
    cfg.device = str(device)
    policy = get_policy_class(cfg.type).from_pretrained(str(path), config=cfg)
    policy.to(device)
    policy.eval()
    policy._tasa_path = path  # where the processors live (motion policies)
    return policy


def paired_commands(action: np.ndarray, pairing: str) -> np.ndarray:
    """The command paired with each q_t of one episode (docs/training.md, "Command pairing").

    `prev` = action[t] (the target in force when q_t was read); `same` = action[t+1] (the command emitted at
    tick t; the last frame pairs with its own action[t]).
    """
    action = np.asarray(action)
    if pairing == "prev":
        return action
    if pairing != "same":
        raise ValueError(f"pairing {pairing!r} must be prev or same")
    return np.concatenate([action[1:], action[-1:]], axis=0)


def selftouch_predictor_from_policy(policy: Any) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """Wrap a loaded tasa_selftouch policy as a numpy predictor over whole episodes."""
    import torch

    pairing = getattr(policy.config, "pairing", "prev")
    device = next(policy.parameters()).device

    def predict(state: np.ndarray, action: np.ndarray) -> np.ndarray:
        q = torch.as_tensor(np.asarray(state, dtype=np.float32), device=device)
        cmd = torch.as_tensor(paired_commands(np.asarray(action, dtype=np.float32), pairing), device=device)
        s_hat, _ = policy.predict_physical(q, cmd)
        return s_hat.detach().cpu().numpy().astype(np.float64)

    return predict


def load_selftouch_predictor(path: str | Path) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    return selftouch_predictor_from_policy(load_pretrained(path, expect=("tasa_selftouch",)))


# Rows of every policy call of a batched rollout (`MotionController.step_batch`): fewer real trials are
# padded up to this many. On a CPU (MKL) a GEMM's row results depend on the batch only below 4 rows, so
# from 4 rows on a trial's commands are the same bits whatever its batch and its neighbours.
MIN_BATCH_ROWS = 4


class MotionController:
    """A trained tasa_motion policy driven one tick at a time: `(q, tactile) -> q_cmd` (rad), `reset()`.

    `step_batch(q (B, n), tactile (B, n_tactile)) -> q_cmd (B, n)` drives B trials at once: the policy keeps
    one recurrent state (and predicted self-touch) per row from the first call after `reset()`, so every
    call until the next reset must bring the same B trials in the same order.
    """

    def __init__(self, policy: Any, preprocessor: Any = None, postprocessor: Any = None) -> None:
        self.policy = policy
        self.pre = preprocessor
        self.post = postprocessor
        self.device = next(policy.parameters()).device
        self.variant = getattr(policy.config, "variant", "")

    def reset(self) -> None:
        self.policy.reset()
        for proc in (self.pre, self.post):
            if proc is not None and hasattr(proc, "reset"):
                proc.reset()

    def __call__(self, q: np.ndarray, tactile: np.ndarray) -> np.ndarray:
        return self._act(np.asarray(q)[None], np.asarray(tactile)[None]).reshape(-1)

    def step_batch(self, q: np.ndarray, tactile: np.ndarray) -> np.ndarray:
        """(B, n) commands (rad) for B trials; rows under MIN_BATCH_ROWS are padded with copies of the last."""
        q, tactile = np.asarray(q), np.asarray(tactile)
        B = q.shape[0]
        if B < MIN_BATCH_ROWS:
            pad = MIN_BATCH_ROWS - B
            q = np.concatenate([q, np.repeat(q[-1:], pad, axis=0)])
            tactile = np.concatenate([tactile, np.repeat(tactile[-1:], pad, axis=0)])
        return self._act(q, tactile)[:B]

    def _act(self, q: np.ndarray, tactile: np.ndarray) -> np.ndarray:
        import torch

        p = self.policy
        q_t = torch.as_tensor(np.asarray(q, dtype=np.float32), device=self.device)
        t_t = torch.as_tensor(np.asarray(tactile, dtype=np.float32), device=self.device)
        with torch.no_grad():
            if self.pre is None and hasattr(p, "state_scaler"):
                # The TaSA policies carry their training statistics: normalise and unnormalise with them.
                batch = {
                    "observation.state": p.state_scaler.normalize(q_t),
                    "observation.tactile": p.tactile_scaler.normalize(t_t),
                }
                action = p.action_scaler.unnormalize(p.select_action(batch))
            else:
                batch = {"observation.state": q_t, "observation.tactile": t_t}
                if self.pre is not None:
                    batch = self.pre(batch)
                action = p.select_action(batch)
                if self.post is not None:
                    action = self.post(action)
        out = np.asarray(action.detach().cpu().numpy(), dtype=np.float64)
        return out.reshape(q_t.shape[0], -1)


def load_motion_controller(path: str | Path) -> MotionController:
    """A tasa_motion checkpoint as a closed-loop controller (its own scaling buffers; processors otherwise)."""
    policy = load_pretrained(path, expect=("tasa_motion",))
    pre = post = None
    folder = policy._tasa_path
    if not hasattr(policy, "state_scaler") and (folder / "policy_preprocessor.json").exists():
        from lerobot.policies.factory import make_pre_post_processors

        pre, post = make_pre_post_processors(policy.config, pretrained_path=str(folder))
    return MotionController(policy, pre, post)
