"""Pushing to the Hugging Face Hub is an explicit opt-in everywhere, and never happens offline or by default."""

import pytest

from tasa_data.datasets.hub import HubPushError, push_checkpoint, push_dataset
from tasa_data.policies.train_cli import MotionArgs, SelftouchArgs
from tasa_data.policies.train_cli import main as train_main
from tasa_data.recorders.record_cli import RecordConfig
from tasa_data.recorders.record_cli import main as record_main


def test_push_is_off_by_default():
    assert RecordConfig().push_to_hub is False
    assert SelftouchArgs().push_to_hub is False
    assert MotionArgs().push_to_hub is False


def test_push_needs_a_repo_id(capsys):
    assert record_main(["--push_to_hub=true", "--rig=fake"]) == 2
    assert "--repo_id" in capsys.readouterr().err
    assert train_main(["selftouch", "--push_to_hub=true"]) == 2
    assert "--repo_id" in capsys.readouterr().err


def test_push_refused_when_offline(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(HubPushError, match="HF_HUB_OFFLINE"):
        push_dataset(tmp_path, "someone/some-dataset")
    with pytest.raises(HubPushError, match="HF_HUB_OFFLINE"):
        push_checkpoint(tmp_path, "someone/some-model")
    with pytest.raises(HubPushError, match="repo id"):
        push_dataset(tmp_path, "local/demo")
