"""Training checkpoints in lerobot's pretrained format plus a small resumable training state (no pickle).

Layout under the output folder: `checkpoints/<step>/pretrained_model/` (config.json, model.safetensors,
processor files: what `from_pretrained` reads), `checkpoints/<step>/training_state/` (optimizer moments and
RNG state in safetensors, progress in JSON), `checkpoints/last` (a link to the newest), and at the end
`pretrained_model/`, `metrics.json` and `training_curve.png`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

PRETRAINED_DIR = "pretrained_model"
STATE_DIR = "training_state"
STATE_FILE = "state.safetensors"
PROGRESS_FILE = "progress.json"


def save_pretrained(directory: Path, policy: Any, preprocessor: Any, postprocessor: Any) -> Path:
    """Write policy + processors so that `PreTrainedPolicy.from_pretrained(directory)` restores them."""
    directory.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(directory)
    preprocessor.save_pretrained(directory)
    postprocessor.save_pretrained(directory)
    return directory


def load_config(directory: str | Path) -> Any:
    """The policy config saved in `directory` (a pretrained_model folder), equal to what
    `PreTrainedConfig.from_pretrained` returns, without the copy of config.json that lerobot 0.6.1 leaves in the temp
    folder on every load (`NamedTemporaryFile(delete=False)`, never removed: a paper run left hundreds). Local folders
    only: the toolkit never loads from the Hub. Pass the result as `from_pretrained(directory, config=...)`."""
    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    path = Path(directory) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: pass a saved policy's pretrained_model folder")
    config = json.loads(path.read_text())
    policy_type = config.pop("type", None)
    if policy_type is None:
        raise ValueError(f"{path} has no 'type' field: not a lerobot policy config")
    try:
        config_cls = PreTrainedConfig.get_choice_class(policy_type)
    except Exception as e:
        raise ValueError(
            f"policy type {policy_type!r} in {path} is not registered (known: {PreTrainedConfig.get_known_choices()})"
        ) from e
    return draccus.decode(config_cls, config)  # what draccus.parse does with the file lerobot writes


def save_checkpoint(
    output_dir: Path,
    step: int,
    policy: Any,
    preprocessor: Any,
    postprocessor: Any,
    tensors: dict[str, torch.Tensor],
    progress: dict[str, Any],
) -> Path:
    """One resumable checkpoint; `checkpoints/last` is switched to it atomically."""
    ckpt = output_dir / "checkpoints" / f"{step:09d}"
    save_pretrained(ckpt / PRETRAINED_DIR, policy, preprocessor, postprocessor)
    state_dir = ckpt / STATE_DIR
    state_dir.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(state_dir / STATE_FILE))
    (state_dir / PROGRESS_FILE).write_text(json.dumps(progress, indent=1), encoding="utf-8")
    last = output_dir / "checkpoints" / "last"
    tmp = output_dir / "checkpoints" / ".last.tmp"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    os.symlink(ckpt.name, tmp)
    os.replace(tmp, last)
    return ckpt


def last_checkpoint(output_dir: Path) -> Path | None:
    last = output_dir / "checkpoints" / "last"
    return last.resolve() if last.exists() else None


def load_training_state(ckpt: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    state_dir = ckpt / STATE_DIR
    return load_file(str(state_dir / STATE_FILE)), json.loads((state_dir / PROGRESS_FILE).read_text(encoding="utf-8"))


def write_metrics(output_dir: Path, metrics: dict[str, Any]) -> Path:
    path = output_dir / "metrics.json"
    path.write_text(json.dumps(metrics, indent=1), encoding="utf-8")
    return path


def plot_curve(output_dir: Path, history: list[dict[str, Any]], title: str) -> Path:
    """Training loss per epoch and validation loss, log scale, as training_curve.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    ep = [h["epoch"] for h in history if "train_loss" in h]
    ax.plot(ep, [h["train_loss"] for h in history if "train_loss" in h], label="train loss")
    val = [h for h in history if "val_loss" in h]
    if val:
        ax.plot([h["epoch"] for h in val], [h["val_loss"] for h in val], "o-", label="validation loss (test split)")
    if val and "val_mean_predictor" in val[0]:
        ax.axhline(val[0]["val_mean_predictor"], color="grey", ls="--", label="mean predictor (validation)")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    path = output_dir / "training_curve.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
