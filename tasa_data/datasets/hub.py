"""Opt-in uploads to the Hugging Face Hub: never the default, never in tests, always named explicitly."""

from __future__ import annotations

import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)


class HubPushError(RuntimeError):
    """An explicit push to the Hub could not be done; the message says what to check."""


def _check_online(what: str) -> None:
    if os.environ.get("HF_HUB_OFFLINE", "0") not in ("", "0", "false", "False"):
        raise HubPushError(f"--push_to_hub asked for {what} but HF_HUB_OFFLINE is set: unset it to push")


def push_dataset(root: str | Path, repo_id: str, private: bool = True) -> None:
    """Upload a local toolkit dataset (data, LeRobot metadata and the meta/tasa sidecar) to `repo_id`, compacted
    first (`compact.compact_dataset`: lerobot's chunked layout)."""
    if not repo_id or repo_id.startswith("local/"):
        raise HubPushError(f"--push_to_hub needs a Hub repo id (user/name), got {repo_id!r}: set --repo_id")
    _check_online(f"dataset {repo_id}")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tasa_data.datasets.atomic import DatasetEditError
    from tasa_data.datasets.compact import compact_dataset

    try:  # the Hub gets lerobot's chunked layout, not thousands of per-episode files
        compact_dataset(root, report=log.info)
    except DatasetEditError as e:
        raise HubPushError(f"{root} could not be compacted before the push: {e}") from None

    log.info("pushing dataset %s from %s to the Hugging Face Hub (private=%s)", repo_id, root, private)
    LeRobotDataset(repo_id, root=root).push_to_hub(private=private)


def push_checkpoint(path: str | Path, repo_id: str, private: bool = True) -> None:
    """Upload a pretrained-format checkpoint folder (config.json, model.safetensors, processors)."""
    if not repo_id or "/" not in repo_id:
        raise HubPushError(f"--push_to_hub needs a Hub repo id (user/name), got {repo_id!r}")
    _check_online(f"checkpoint {repo_id}")
    from huggingface_hub import HfApi

    api = HfApi()
    api.create_repo(repo_id, private=private, exist_ok=True)
    api.upload_folder(repo_id=repo_id, folder_path=str(path), repo_type="model")
    log.info("pushed checkpoint %s to %s", path, repo_id)
