"""tasa-train both phases on small generated datasets, and stock lerobot-train with the plugin policies."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

import pytest
import torch
from policy_data import write_dataset

from tasa_data.policies import train_cli
from tasa_data.policies.modeling_tasa_motion import TasaMotionPolicy
from tasa_data.policies.modeling_tasa_selftouch import TasaSelftouchPolicy
from tasa_data.policies.training import TrainingError

# This module loads through lerobot's stock from_pretrained on purpose: its temp files stay in each test's folder.
pytestmark = pytest.mark.usefixtures("stock_load_temp")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("train") / "self_touch", n_episodes=10, length=60, test_every=5)


def selftouch(dataset, out, *extra):
    argv = ["selftouch", f"--dataset.root={dataset}", f"--output_dir={out}", "--progress=false", "--device=cpu"]
    return train_cli.main([*argv, *extra])


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "st"
    assert selftouch(dataset, out, "--epochs=120", "--eval_every=40", "--seed=1") == 0
    return out


def test_short_selftouch_run_beats_the_mean_predictor_on_held_out_episodes(trained):
    m = json.loads((trained / "metrics.json").read_text())
    assert m["val_frames"] == 120 and m["train_frames"] == 480
    assert m["final_val_loss"] < 0.5 * m["val_mean_predictor"], m
    assert [h["epoch"] for h in m["history"] if "val_loss" in h] == [40, 80, 120]
    # The loss trend over the last 12 epochs against the 12 before, for the "cut while still learning" warning.
    c = m["convergence"]
    assert c["tail_epochs"] == 12 and isinstance(c["still_improving"], bool) and c["loss_last"] > 0
    assert (trained / "training_curve.png").stat().st_size > 1000
    policy = TasaSelftouchPolicy.from_pretrained(trained / "pretrained_model")
    assert not policy.training and policy.config.pairing == "prev"
    assert (trained / "pretrained_model" / "policy_preprocessor.json").exists()


def test_same_seed_same_weights_and_resume_equals_an_uninterrupted_run(dataset, tmp_path):
    assert selftouch(dataset, tmp_path / "a", "--epochs=4", "--seed=5") == 0
    assert selftouch(dataset, tmp_path / "b", "--epochs=4", "--seed=5") == 0
    assert selftouch(dataset, tmp_path / "c", "--epochs=2", "--seed=5") == 0
    assert selftouch(dataset, tmp_path / "c", "--epochs=4", "--seed=5", "--resume=true") == 0
    weights = [
        TasaSelftouchPolicy.from_pretrained(tmp_path / r / "pretrained_model").fcn.state_dict() for r in ("a", "b", "c")
    ]
    for k in weights[0]:
        assert torch.equal(weights[0][k], weights[1][k]), k
        torch.testing.assert_close(weights[0][k], weights[2][k], rtol=0, atol=1e-6)
    # A finished run is not overwritten.
    assert selftouch(dataset, tmp_path / "a", "--epochs=4") == 2


def test_bad_input_is_a_one_line_error(dataset, tmp_path, capsys):
    assert train_cli.main(["selftouch", f"--output_dir={tmp_path / 'x'}"]) == 2
    assert "--dataset.root" in capsys.readouterr().err
    assert train_cli.main(["motion", f"--dataset.root={dataset}", f"--output_dir={tmp_path / 'y'}"]) == 2
    assert "--selftouch.path" in capsys.readouterr().err
    with pytest.raises(TrainingError):
        from tasa_data.policies.training import resolve_device

        resolve_device("tpu")


def test_motion_training_keeps_the_fcn_frozen_and_loads_back(dataset, trained, tmp_path):
    out = tmp_path / "motion"
    argv = [
        "motion",
        f"--dataset.root={dataset}",
        f"--output_dir={out}",
        f"--selftouch.path={trained / 'pretrained_model'}",
        "--epochs=3",
        "--progress=false",
        "--device=cpu",
        "--train_mix=0.5",
    ]
    assert train_cli.main(argv) == 0
    motion = TasaMotionPolicy.from_pretrained(out / "pretrained_model")
    fcn = TasaSelftouchPolicy.from_pretrained(trained / "pretrained_model")
    for k, v in fcn.state_dict().items():
        assert torch.equal(motion.selftouch.state_dict()[k], v), k
    m = json.loads((out / "metrics.json").read_text())
    assert m["variant"] == "rt_self" and m["epochs"] == 3 and "final_val_loss" in m
    assert m["convergence"]["still_improving"] is None  # 3 epochs: too short to tell


@pytest.mark.e2e
def test_stock_lerobot_train_trains_the_plugin_and_its_checkpoint_loads(dataset, tmp_path):
    out = tmp_path / "lerobot_run"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
    env["TMPDIR"] = tempfile.gettempdir()
    cmd = [
        os.path.join(os.path.dirname(sys.executable), "lerobot-train"),
        "--policy.discover_packages_path=tasa_data.policies",
        "--policy.type=tasa_selftouch",
        "--dataset.repo_id=local/self_touch",
        f"--dataset.root={dataset}",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        "--steps=6",
        "--batch_size=8",
        "--num_workers=0",
        "--save_freq=6",
        "--log_freq=3",
        "--wandb.enable=false",
        f"--output_dir={out}",
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    # The generic route a lerobot tool takes: config.json's type -> the plugin class -> from_pretrained.
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    policy = get_policy_class(cfg.type).from_pretrained(ckpt)
    assert isinstance(policy, TasaSelftouchPolicy)
    assert sum(p.numel() for p in policy.parameters()) == 29_884
    # pairing=prev reads the frame's own action (one frame, no lookup); s_hat has the tactile size.
    assert policy.config.action_delta_indices is None
    s_hat = policy.select_action({"observation.state": torch.zeros(1, 8), "action": torch.zeros(1, 8)})
    assert s_hat.shape == (1, 180)
