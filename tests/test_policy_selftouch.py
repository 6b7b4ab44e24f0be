"""The self-touch FCN as a lerobot policy: Table I shapes, pairing, normalisation, save/load, fused step."""

from __future__ import annotations

import copy
import itertools

import numpy as np
import pytest
import torch

from tasa_data.hand import DEFAULT_PROFILE, FOUR_FINGER_PROFILE
from tasa_data.policies.configuration_tasa_selftouch import TasaSelftouchConfig
from tasa_data.policies.fused_fcn import FusedFCNTrainer
from tasa_data.policies.modeling_tasa_selftouch import SelftouchFCN, TasaSelftouchPolicy
from tasa_data.policies.scaling import MinMaxScaler


def make_policy(profile=DEFAULT_PROFILE, **kw) -> TasaSelftouchPolicy:
    cfg = TasaSelftouchConfig(device="cpu", push_to_hub=False, **kw)
    cfg.set_profile(profile)
    return TasaSelftouchPolicy(cfg)


def table_i_params(n_in: int, n_out: int) -> int:
    widths = [n_in, 64, 128, 64, n_out]
    return sum(a * b + b for a, b in itertools.pairwise(widths))


@pytest.mark.parametrize("profile", [DEFAULT_PROFILE, FOUR_FINGER_PROFILE], ids=["index_thumb", "four_finger"])
def test_layers_and_parameter_count_follow_table_i(profile):
    policy = make_policy(profile)
    lins = policy.fcn.linears()
    n, nt = profile.n_joints, profile.n_tactile
    assert [(m.in_features, m.out_features) for m in lins] == [(2 * n, 64), (64, 128), (128, 64), (64, nt + n)]
    # Dropout after the first two GELUs only (encoder), a GELU on the output.
    assert policy.fcn.dropout_after() == [True, True, False, False]
    assert isinstance(list(policy.fcn.net)[-1], torch.nn.GELU)
    assert sum(p.numel() for p in policy.parameters()) == table_i_params(2 * n, nt + n)
    if profile is DEFAULT_PROFILE:
        assert sum(p.numel() for p in policy.parameters()) == 29_884  # 16 -> 188 as printed in Table I


def test_forward_and_select_action_shapes():
    policy = make_policy()
    B, n, nt = 5, DEFAULT_PROFILE.n_joints, DEFAULT_PROFILE.n_tactile
    batch = {
        "observation.state": torch.rand(B, n) * 2 - 1,
        "observation.tactile": torch.rand(B, nt) * 2 - 1,
        "action": torch.rand(B, 2, n) * 2 - 1,
    }
    loss, metrics = policy.forward(batch)
    assert loss.ndim == 0 and loss.item() > 0
    assert set(metrics) == {"tactile_mse", "aux_mse"}
    policy.eval()
    assert policy.select_action(batch).shape == (B, nt)
    assert policy.select_action({"observation.state": batch["observation.state"][0]}).shape == (1, nt)


def test_pairing_prev_uses_the_command_in_force_and_same_the_next_one():
    n = DEFAULT_PROFILE.n_joints
    # lerobot's two frames under pairing=same: [action[t], action[t+1]].
    action = torch.stack([torch.full((3, n), -0.5), torch.full((3, n), 0.5)], dim=1)
    state = torch.zeros(3, n)
    for pairing, expected in (("prev", -0.5), ("same", 0.5)):
        policy = make_policy(pairing=pairing).eval()
        got = policy.select_action({"observation.state": state, "action": action})
        want, _ = policy.predict_normalized(state, torch.full((3, n), expected))
        torch.testing.assert_close(got, policy.tactile_scaler.unnormalize(want))
    # prev needs only the frame's own action (no multi-frame lookup in stock lerobot-train); same action[t+1].
    assert TasaSelftouchConfig(device="cpu", pairing="prev").action_delta_indices is None
    assert TasaSelftouchConfig(device="cpu", pairing="same").action_delta_indices == [0, 1]
    with pytest.raises(ValueError, match="pairing"):
        TasaSelftouchConfig(device="cpu", pairing="next")


def test_pairing_indices_agree_in_training_evaluation_and_lerobot():
    from tasa_data.datasets.loading import EpisodeArrays
    from tasa_data.evaluation.policy_io import paired_commands as eval_paired
    from tasa_data.policies.training import paired_commands as train_paired

    n = DEFAULT_PROFILE.n_joints
    action = np.repeat(np.arange(7, dtype=np.float32)[:, None], n, axis=1)  # action[t] = t
    arrays = EpisodeArrays.__new__(EpisodeArrays)
    arrays.action = action
    arrays.starts = np.array([0, 4])
    arrays.lengths = np.array([4, 3])
    # prev = action[t]; same = action[t+1], an episode's last frame its own action[t].
    np.testing.assert_array_equal(train_paired(arrays, "prev")[:, 0], [0, 1, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(train_paired(arrays, "same")[:, 0], [1, 2, 3, 3, 5, 6, 6])
    np.testing.assert_array_equal(eval_paired(action[4:], "prev")[:, 0], [4, 5, 6])
    np.testing.assert_array_equal(eval_paired(action[4:], "same")[:, 0], [5, 6, 6])


def test_feature_mismatch_names_the_flag():
    from lerobot.configs.types import FeatureType, PolicyFeature

    cfg = TasaSelftouchConfig(device="cpu")
    cfg.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (16,)),
        "observation.tactile": PolicyFeature(FeatureType.STATE, (360,)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (16,))}
    with pytest.raises(ValueError, match="active_fingers"):
        TasaSelftouchPolicy(cfg)


def test_minmax_scaler_matches_lerobot_normaliser_and_round_trips(tmp_path):
    from tasa_data.policies.processor_tasa_selftouch import make_tasa_selftouch_pre_post_processors
    from tasa_data.policies.training import policy_features

    rng = np.random.default_rng(0)
    n, nt = DEFAULT_PROFILE.n_joints, DEFAULT_PROFILE.n_tactile
    state = rng.uniform(-1, 2, (50, n)).astype(np.float32)
    tactile = rng.uniform(0, 300, (50, nt)).astype(np.float32)
    tactile[:, 0] = 7.0  # a taxel that never changes: lerobot maps it to -1
    stats = {
        "observation.state": {"min": state.min(0), "max": state.max(0)},
        "observation.tactile": {"min": tactile.min(0), "max": tactile.max(0)},
        "action": {"min": state.min(0), "max": state.max(0)},
    }
    cfg = TasaSelftouchConfig(device="cpu", push_to_hub=False)

    class _A:  # stand-in for EpisodeArrays in policy_features
        n_joints, n_tactile = n, nt

    cfg.input_features, cfg.output_features = policy_features(_A)
    pre, _ = make_tasa_selftouch_pre_post_processors(cfg, dataset_stats=stats)
    out = pre({"observation.state": torch.from_numpy(state), "observation.tactile": torch.from_numpy(tactile)})
    scaler = MinMaxScaler(nt, stats["observation.tactile"])
    torch.testing.assert_close(out["observation.tactile"], scaler.normalize(torch.from_numpy(tactile)))
    assert float(out["observation.tactile"][:, 0].max()) == -1.0
    assert float(out["observation.tactile"].max()) <= 1.0 + 1e-6
    back = scaler.unnormalize(scaler.normalize(torch.from_numpy(tactile)))
    torch.testing.assert_close(back[:, 1:], torch.from_numpy(tactile)[:, 1:], rtol=1e-5, atol=1e-3)
    # The preprocessor saves and reloads with the same statistics.
    pre.save_pretrained(tmp_path)
    from lerobot.processor import PolicyProcessorPipeline

    pre2 = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    out2 = pre2({"observation.state": torch.from_numpy(state), "observation.tactile": torch.from_numpy(tactile)})
    torch.testing.assert_close(out2["observation.tactile"], out["observation.tactile"])


def test_save_then_from_pretrained_gives_identical_outputs(tmp_path, stock_load_temp):
    torch.manual_seed(3)
    stats = {
        "observation.tactile": {
            "min": np.zeros(DEFAULT_PROFILE.n_tactile),
            "max": np.full(DEFAULT_PROFILE.n_tactile, 50.0),
        }
    }
    cfg = TasaSelftouchConfig(device="cpu", push_to_hub=False, pairing="same", aux_loss_weight=0.3)
    policy = TasaSelftouchPolicy(cfg, dataset_stats=stats).eval()
    policy.save_pretrained(tmp_path)
    loaded = TasaSelftouchPolicy.from_pretrained(tmp_path)
    assert loaded.config.pairing == "same" and loaded.config.aux_loss_weight == 0.3
    q = torch.rand(4, DEFAULT_PROFILE.n_joints)
    c = torch.rand(4, DEFAULT_PROFILE.n_joints)
    torch.testing.assert_close(loaded.predict_physical(q, c)[0], policy.predict_physical(q, c)[0], rtol=0, atol=0)
    # lerobot's generic loader finds the plugin class from config.json.
    from lerobot.policies.factory import get_policy_class

    assert get_policy_class("tasa_selftouch") is TasaSelftouchPolicy


def test_fused_step_equals_autograd_and_torch_adam():
    torch.manual_seed(0)
    fcn = SelftouchFCN(16, 188, [64, 128], [64], dropout=0.0)
    ref = copy.deepcopy(fcn)
    colw = torch.cat([torch.full((180,), 1 / 180), torch.full((8,), 0.5 / 8)])
    trainer = FusedFCNTrainer(fcn, colw, dropout=0.0, lr=1e-3)
    X, Y = torch.rand(300, 16) * 2 - 1, torch.rand(300, 188)
    idx = torch.randint(0, 300, (6, 50))
    trainer.run(X, Y, idx, torch.Generator().manual_seed(0))
    opt = torch.optim.Adam(ref.parameters(), lr=1e-3)
    for rows in idx:
        loss = (((ref(X[rows]) - Y[rows]) ** 2) * colw).sum() / rows.numel()
        opt.zero_grad()
        loss.backward()
        opt.step()
    trainer.write_to(fcn)
    for a, b in zip(fcn.parameters(), ref.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=2e-6)


def test_fused_trainer_without_cuda_runs_eagerly_with_dropout():
    torch.manual_seed(0)
    fcn = SelftouchFCN(16, 188, [64, 128], [64], dropout=0.2)
    trainer = FusedFCNTrainer(fcn, torch.full((188,), 1 / 188), dropout=0.2, lr=1e-3)
    assert trainer.use_cuda_graph(3, 20) is False  # the CPU fallback: no graph, the same step eagerly
    X, Y = torch.rand(200, 16) * 2 - 1, torch.rand(200, 188)
    idx = torch.randint(0, 200, (3, 20))
    before = trainer.flat.clone()
    losses = trainer.run(X, Y, idx, torch.Generator().manual_seed(0))
    assert losses.shape == (3,) and torch.isfinite(losses).all()
    assert not torch.equal(before, trainer.flat) and int(trainer.step_count) == 3
