"""tasa-train's fast paths keep the models and numbers of the plain ones: lerobot-free start-up of phase 1."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import torch
from policy_data import write_dataset

from tasa_data.hand import get_profile
from tasa_data.policies import configuration_tasa_selftouch as cst
from tasa_data.policies import training
from tasa_data.policies.fused_fcn import TableIFCN
from tasa_data.policies.modeling_tasa_selftouch import TasaSelftouchPolicy


@pytest.mark.parametrize("hand", ["default", "four_finger"])
def test_table_i_fcn_draws_the_policys_initial_weights(hand):
    settings = training.SelftouchSettings(profile=get_profile(hand), dropout=0.1)
    config = settings.build()
    torch.manual_seed(3)
    policy = TasaSelftouchPolicy(config)
    torch.manual_seed(3)
    fcn = TableIFCN(settings.input_dim, settings.output_dim, settings.encoder_dims, settings.decoder_dims, 0.1)
    ref = policy.fcn.state_dict()
    assert list(fcn.state_dict()) == list(ref)
    for k, v in fcn.state_dict().items():
        assert torch.equal(v, ref[k]), k
    assert fcn.dropout_after() == policy.fcn.dropout_after()
    assert str(fcn.net) == str(policy.fcn.net)


def test_settings_repeat_the_config_defaults_and_checks():
    assert training.SELFTOUCH_PAIRINGS == cst.PAIRINGS
    assert training.SELFTOUCH_AUX_TARGETS == cst.AUX_TARGETS
    default = cst.TasaSelftouchConfig(device="cpu", push_to_hub=False)
    assert list(training.SELFTOUCH_ENCODER_DIMS) == default.encoder_dims
    assert list(training.SELFTOUCH_DECODER_DIMS) == default.decoder_dims
    s = training.SelftouchSettings(profile=get_profile("default"))
    built = s.build()
    for name in ("pairing", "aux_target", "aux_loss_weight", "tactile_loss_weight", "dropout", "optimizer_lr"):
        assert getattr(built, name) == getattr(default, name), name
    assert built.profile == default.profile
    for bad in ({"pairing": "next"}, {"aux_target": "both"}, {"dropout": 1.0}):
        with pytest.raises(training.TrainingError):
            training.SelftouchSettings(profile=get_profile("default"), **bad)


def test_fresh_selftouch_run_reaches_its_first_step_without_lerobot(tmp_path, stock_load_temp):
    root = write_dataset(tmp_path / "st", n_episodes=4, length=60, test_every=2)
    out = tmp_path / "run"
    code = f"""
import sys
from tasa_data.policies import fused_fcn, train_cli
seen = []
orig = fused_fcn.FusedFCNTrainer.run
def run(self, *a, **k):
    seen.append(any(m == "lerobot" or m.startswith("lerobot.") for m in sys.modules))
    return orig(self, *a, **k)
fused_fcn.FusedFCNTrainer.run = run
rc = train_cli.main(["selftouch", "--dataset.root={root}", "--output_dir={out}", "--epochs=3",
                     "--progress=false", "--device=cpu"])
print("RESULT", rc, seen[0], "lerobot" in sys.modules)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert "RESULT 0 False True" in proc.stdout, proc.stdout + proc.stderr[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["epochs"] == 3 and m["first_step_at"] is not None
    policy = TasaSelftouchPolicy.from_pretrained(out / "pretrained_model")
    assert sum(p.numel() for p in policy.parameters()) == 29_884


def _trainer_and_batches(seed: int = 0):
    from tasa_data.policies.fused_fcn import FusedFCNTrainer

    torch.manual_seed(seed)
    fcn = TableIFCN(16, 188, [64, 128], [64], 0.2)
    X, Y = torch.rand(300, 16) * 2 - 1, torch.rand(300, 188)
    idx = torch.randint(0, 300, (4, 50))
    return FusedFCNTrainer(fcn, torch.full((188,), 1 / 188), dropout=0.2), fcn, X, Y, idx


def test_a_failed_compile_falls_back_to_the_eager_step_with_the_same_numbers():
    from tasa_data.policies.fused_fcn import FusedFCNTrainer

    trainer, fcn, X, Y, idx = _trainer_and_batches()
    eager = FusedFCNTrainer(fcn, torch.full((188,), 1 / 188), dropout=0.2)

    def broken(*args):  # writes into the state, then fails like an inductor kernel that will not load
        trainer.flat.add_(1.0)
        raise OSError("kernel.so: file too short")

    trainer._compiled, trainer._fused_adam = broken, False
    losses = trainer.run(X, Y, idx, torch.Generator().manual_seed(5))
    ref = eager.run(X, Y, idx, torch.Generator().manual_seed(5))
    assert trainer._compiled is None  # later calls stay eager
    assert torch.equal(losses, ref)
    for a, b in zip(trainer.state_tensors(), eager.state_tensors()):
        assert torch.equal(a, b)


def test_compile_uses_a_private_kernel_cache_unless_one_is_set(monkeypatch, tmp_path):
    from tasa_data.policies import fused_fcn

    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.setattr(fused_fcn, "_PRIVATE_CACHE", None)
    first = fused_fcn.private_inductor_cache()
    assert first.startswith(str(Path(tempfile.gettempdir()) / "tasa-inductor-")) and Path(first).is_dir()
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == first
    assert fused_fcn.private_inductor_cache() == first  # one folder per process
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    assert fused_fcn.private_inductor_cache() == str(tmp_path)
    # Inductor puts its shared default into the variable when it first needs a folder (cache_dir()): still private.
    from torch._inductor.runtime.cache_dir_utils import cache_dir, default_cache_dir

    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR")
    assert cache_dir() == default_cache_dir() == os.environ["TORCHINDUCTOR_CACHE_DIR"]
    assert fused_fcn.private_inductor_cache() == first
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == first


def test_compile_without_a_cpp_compiler_is_a_training_error(monkeypatch, tmp_path):
    from tasa_data.policies import fused_fcn

    monkeypatch.setattr(fused_fcn.shutil, "which", lambda name: None)
    trainer = _trainer_and_batches()[0]
    with pytest.raises(RuntimeError, match="C\\+\\+ compiler"):
        trainer.compile()
    assert trainer._compiled is None
    root = write_dataset(tmp_path / "st", n_episodes=2, length=60, test_every=0)
    opts = training.RunOptions(
        dataset_root=root, output_dir=tmp_path / "run", epochs=1, batch_size=20, lr=1e-3, device="cpu",
        compile=True, progress=False, val_split=None,
    )  # fmt: skip
    with pytest.raises(training.TrainingError, match="C\\+\\+ compiler"):
        training.train_selftouch(opts, training.SelftouchSettings(profile=get_profile("default")))


def test_compile_auto_compiles_only_long_cpu_runs_that_can_build(monkeypatch, caplog):
    from tasa_data.policies import fused_fcn

    cpu, big = torch.device("cpu"), fused_fcn.AUTO_COMPILE_MIN_SAMPLES
    assert training.use_compile(True, cpu, 10) and not training.use_compile(False, cpu, 10 * big)  # forced
    assert not training.use_compile(None, cpu, big - 1)  # demo-sized runs stay eager: no 90 s build
    assert not training.use_compile(None, torch.device("cuda"), 10 * big)  # the GPU replays CUDA graphs instead
    monkeypatch.setattr(fused_fcn.shutil, "which", lambda name: "/usr/bin/g++")
    with caplog.at_level("INFO", logger="tasa_data.policies.training"):
        assert training.use_compile(None, cpu, 1_600_000_000)  # the paper's schedule
    assert "1600 million samples" in caplog.text and "--compile=false" in caplog.text
    monkeypatch.setattr(fused_fcn.shutil, "which", lambda name: None)
    caplog.clear()
    with caplog.at_level("INFO", logger="tasa_data.policies.training"):
        assert not training.use_compile(None, cpu, 1_600_000_000)  # no compiler: eager, said, not an error
    assert "no C++ compiler" in caplog.text


def test_compile_flag_takes_auto_true_or_false(tmp_path):
    from tasa_data.cli import CliError
    from tasa_data.policies.train_cli import _compile_choice

    assert _compile_choice("auto") is None and _compile_choice("true") is True and _compile_choice("False") is False
    assert _compile_choice(True) is True  # a config file's boolean
    with pytest.raises(CliError, match="auto, true or false"):
        _compile_choice("yes please")
