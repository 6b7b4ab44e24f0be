"""The motion LSTM as a lerobot policy: Table II shapes per variant, the frozen FCN, rollouts, select_action."""

from __future__ import annotations

import shutil

import pytest
import torch
from policy_data import selftouch_checkpoint

from tasa_data.hand import DEFAULT_PROFILE, FOUR_FINGER_PROFILE, MOTION_VARIANTS
from tasa_data.policies.configuration_tasa_motion import TasaMotionConfig
from tasa_data.policies.modeling_tasa_motion import TasaMotionPolicy


@pytest.fixture(scope="module")
def st_paths(tmp_path_factory):
    base = tmp_path_factory.mktemp("selftouch")
    return {
        "default": selftouch_checkpoint(base / "default", DEFAULT_PROFILE),
        "four": selftouch_checkpoint(base / "four", FOUR_FINGER_PROFILE),
    }


def make(st_paths, variant="rt_self", profile=DEFAULT_PROFILE, **kw) -> TasaMotionPolicy:
    cfg = TasaMotionConfig(device="cpu", push_to_hub=False, variant=variant, **kw)
    cfg.set_profile(profile)
    if variant != "rt_only":
        cfg.selftouch_path = str(st_paths["default" if profile is DEFAULT_PROFILE else "four"])
    return TasaMotionPolicy(cfg)


def lstm_params(n_in: int, hidden: int = 100) -> int:
    return 4 * hidden * (n_in + hidden) + 8 * hidden


@pytest.mark.parametrize("profile", [DEFAULT_PROFILE, FOUR_FINGER_PROFILE], ids=["index_thumb", "four_finger"])
@pytest.mark.parametrize("variant", MOTION_VARIANTS)
def test_shapes_and_trainable_parameters_follow_table_ii(st_paths, variant, profile):
    policy = make(st_paths, variant, profile)
    n, nt = profile.n_joints, profile.n_tactile
    n_in = {"rt_self": n + 2 * nt, "rt_only": n + nt, "rt_ext": n + 2 * nt}[variant]
    assert policy.cell.input_size == n_in == profile.motion_input_dim(variant)
    assert policy.cell.hidden_size == 100
    dec = [m for m in policy.decoder if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in dec] == [(100, 128), (128, nt + 2 * n)]
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    assert trainable == lstm_params(n_in) + (100 * 128 + 128) + (128 * (nt + 2 * n) + nt + 2 * n)
    if profile is DEFAULT_PROFILE:
        assert n_in == {"rt_self": 368, "rt_only": 188, "rt_ext": 368}[variant]
        assert nt + 2 * n == 196
    assert (policy.selftouch is None) == (variant == "rt_only")


def test_frozen_fcn_gets_no_gradient_and_stays_in_eval_mode(st_paths):
    policy = make(st_paths, "rt_self")
    before = {k: v.clone() for k, v in policy.selftouch.state_dict().items()}
    policy.train()
    assert policy.training and not policy.selftouch.training
    assert all(not p.requires_grad for p in policy.selftouch.parameters())
    opt = torch.optim.Adam(policy.get_optim_params(), lr=1e-2)
    B, L = 4, 6
    batch = {
        "observation.state": torch.rand(B, L, 8) * 2 - 1,
        "observation.tactile": torch.rand(B, L, 180) * 2 - 1,
        "action": torch.rand(B, L, 8) * 2 - 1,
    }
    for _ in range(3):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert all(p.grad is None for p in policy.selftouch.parameters())
    assert policy.cell.weight_ih.grad is not None
    for k, v in policy.selftouch.state_dict().items():
        assert torch.equal(v, before[k]), k


@pytest.mark.parametrize("variant", MOTION_VARIANTS)
def test_closed_loop_rollout_shapes_and_teacher_forcing_paths_agree(st_paths, variant):
    policy = make(st_paths, variant, selftouch_source="measured").eval()
    B, L = 3, 9
    q, T, c = torch.rand(B, L, 8), torch.rand(B, L, 180), torch.rand(B, L, 8)
    y_fused = policy.rollout(q, T, c, mix=1.0)
    assert y_fused.shape == (B, L, 196)
    # The step-by-step loop with (almost) full teacher forcing equals the fused LSTM call.
    torch.testing.assert_close(policy.rollout(q, T, c, mix=1.0 - 1e-7), y_fused, rtol=1e-4, atol=1e-5)
    closed = make(st_paths, variant).eval().rollout(q, T, c, mix=0.0)
    assert closed.shape == (B, L, 196) and torch.isfinite(closed).all()


def test_select_action_keeps_state_until_reset(st_paths):
    policy = make(st_paths, "rt_self").eval()
    frame = {"observation.state": torch.zeros(8), "observation.tactile": torch.zeros(180)}  # unbatched, as at inference
    a1 = policy.select_action(frame)
    a2 = policy.select_action(frame)
    assert a1.shape == (1, 8)
    assert not torch.allclose(a1, a2), "the recurrent state should change the second answer"
    pred = policy.last_prediction_physical()
    assert pred["tactile"].shape == (1, 180) and pred["action"].shape == (1, 8)
    policy.reset()
    assert policy.last_prediction_physical() is None
    torch.testing.assert_close(policy.select_action(frame), a1)
    # Ticks equal a teacher-forced rollout over the same frames (measured self-touch, rt_only).
    tf = make(st_paths, "rt_only").eval()
    q, T = torch.rand(1, 5, 8), torch.rand(1, 5, 180)
    y = tf.rollout(q, T, q)
    steps = [tf.select_action({"observation.state": q[:, t], "observation.tactile": T[:, t]}) for t in range(5)]
    torch.testing.assert_close(torch.stack(steps, 1), tf.split(y)[2], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("variant", ["rt_self", "rt_ext"])
def test_predict_step_pairs_the_command_in_force_as_the_closed_loop_rollout_does(st_paths, variant):
    # Free-running closed loop (mix = 0): the command in force at t+1 is the one emitted at t, in training
    # (rollout) and at inference (predict_step) alike; the first tick gets the recorded action[0].
    policy = make(st_paths, variant, inference_mix=0.0).eval()
    q, T, c = torch.rand(1, 6, 8), torch.rand(1, 6, 180), torch.rand(1, 6, 8)
    y = policy.rollout(q, T, c, mix=0.0)
    policy.reset()
    steps = [policy.predict_step({"observation.state": q[:, 0], "observation.tactile": T[:, 0], "action": c[:, 0]})]
    steps += [policy.predict_step({"observation.state": q[:, t], "observation.tactile": T[:, t]}) for t in range(1, 6)]
    torch.testing.assert_close(torch.stack([s["action"] for s in steps], 1), policy.split(y)[2], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(torch.stack([s["tactile"] for s in steps], 1), policy.split(y)[0], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("variant", ["rt_self", "rt_ext"])
def test_training_rollout_feeds_the_fcn_what_deployment_feeds_it(st_paths, variant):
    # The paper's s_hat_{t+1} = f(q_hat_{t+1}, q_hat_des): the teacher-forced training rollout (sensors fed, the
    # model's own command into the FCN) computes exactly the ticks a deployed policy computes from the same
    # sensors, and the demonstration's commands after the first tick reach none of its outputs.
    policy = make(st_paths, variant).eval()
    q, T, c = torch.rand(2, 6, 8) * 2 - 1, torch.rand(2, 6, 180) * 2 - 1, torch.rand(2, 6, 8) * 2 - 1
    y = policy.rollout(q, T, c)
    other = c.clone()
    other[:, 1:] = torch.rand(2, 5, 8) * 2 - 1
    torch.testing.assert_close(policy.rollout(q, T, other), y, rtol=0, atol=0)
    policy.reset()
    ticks = [policy.predict_step({"observation.state": q[:, 0], "observation.tactile": T[:, 0], "action": c[:, 0]})]
    ticks += [policy.predict_step({"observation.state": q[:, t], "observation.tactile": T[:, t]}) for t in range(1, 6)]
    torch.testing.assert_close(torch.stack([s["action"] for s in ticks], 1), policy.split(y)[2], rtol=1e-4, atol=1e-5)
    # `recorded` teacher-forces the FCN's command half with the demonstration instead.
    recorded = make(st_paths, variant, selftouch_command="recorded").eval()
    recorded.load_state_dict(policy.state_dict())
    assert not torch.allclose(recorded.rollout(q, T, other), recorded.rollout(q, T, c))


def test_unknown_selftouch_command_is_refused():
    with pytest.raises(ValueError, match="selftouch_command"):
        TasaMotionConfig(device="cpu", push_to_hub=False, selftouch_command="leader")


@pytest.mark.parametrize("command", ["predicted", "recorded"])
@pytest.mark.parametrize("variant", ["rt_self", "rt_ext"])
def test_batched_closed_loop_rollout_equals_the_step_loop_with_its_gradients(st_paths, variant, command):
    # mix = 1 with predicted self-touch takes the batched path (_rollout_closed); mix just below 1 the loop.
    policy = make(st_paths, variant, selftouch_command=command).eval()
    q, T, c = torch.rand(3, 7, 8) * 2 - 1, torch.rand(3, 7, 180) * 2 - 1, torch.rand(3, 7, 8) * 2 - 1
    grads = []
    for mix in (1.0, 1.0 - 1e-7):
        policy.zero_grad()
        y = policy.rollout(q, T, c, mix=mix)
        y.square().mean().backward()
        grads.append((y.detach(), [p.grad.clone() for p in policy.get_optim_params()]))
    torch.testing.assert_close(grads[0][0], grads[1][0], rtol=1e-4, atol=1e-5)
    for a, b in zip(grads[0][1], grads[1][1]):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-6)
    assert all(p.grad is None for p in policy.selftouch.parameters())


@pytest.mark.parametrize("variant", MOTION_VARIANTS)
def test_folded_tick_equals_the_module_path(st_paths, variant):
    policy = make(st_paths, variant, inference_mix=0.7).eval()
    q, T = torch.rand(1, 5, 8) * 2 - 1, torch.rand(1, 5, 180) * 2 - 1
    runs = []
    for folded in (True, False):
        policy.folded_tick = folded
        policy.reset()
        runs.append(torch.stack([policy.select_action({"observation.state": q[:, t], "observation.tactile": T[:, t]})
                                 for t in range(5)]))  # fmt: skip
    torch.testing.assert_close(runs[0], runs[1], rtol=1e-4, atol=1e-5)
    # The folded weights follow the module's: change one and the next tick uses it.
    with torch.no_grad():
        policy.decoder[0].bias.add_(0.5)
    policy.folded_tick = True
    policy.reset()
    a = policy.select_action({"observation.state": q[:, 0], "observation.tactile": T[:, 0]})
    policy.folded_tick = False
    policy.reset()
    torch.testing.assert_close(a, policy.select_action({"observation.state": q[:, 0], "observation.tactile": T[:, 0]}))


def test_save_then_from_pretrained_is_self_contained(st_paths, tmp_path, stock_load_temp):
    st_copy = tmp_path / "st"
    shutil.copytree(st_paths["default"], st_copy)
    cfg = TasaMotionConfig(device="cpu", push_to_hub=False, variant="rt_ext", selftouch_path=str(st_copy))
    policy = TasaMotionPolicy(cfg).eval()
    policy.save_pretrained(tmp_path / "motion")
    shutil.rmtree(st_copy)  # the motion checkpoint carries the frozen FCN itself
    loaded = TasaMotionPolicy.from_pretrained(tmp_path / "motion")
    assert loaded.config.selftouch_pairing == "prev" and loaded.config.variant == "rt_ext"
    q, T, c = torch.rand(2, 4, 8), torch.rand(2, 4, 180), torch.rand(2, 4, 8)
    torch.testing.assert_close(loaded.rollout(q, T, c), policy.rollout(q, T, c), rtol=0, atol=0)
    assert not loaded.selftouch.training


def test_missing_selftouch_checkpoint_is_a_clear_error():
    with pytest.raises(ValueError, match="selftouch_path"):
        TasaMotionPolicy(TasaMotionConfig(device="cpu", variant="rt_self"))


def _ticks(policy: TasaMotionPolicy, q: torch.Tensor, T: torch.Tensor, c0: torch.Tensor | None = None) -> torch.Tensor:
    """predict_step over a (B, L, ...) sequence, [action, tactile, state] per tick stacked as (L, B, out)."""
    policy.reset()
    out = []
    for t in range(q.shape[1]):
        batch = {"observation.state": q[:, t], "observation.tactile": T[:, t]}
        if t == 0 and c0 is not None:
            batch["action"] = c0
        s = policy.predict_step(batch)
        out.append(torch.cat([s["action"], s["tactile"], s["state"]], dim=-1))
    return torch.stack(out)


@pytest.mark.parametrize(
    "variant,kw",
    [
        ("rt_self", {}),
        ("rt_self", {"selftouch_source": "measured"}),
        ("rt_self", {"inference_mix": 0.6}),
        ("rt_ext", {}),
        ("rt_ext", {"selftouch_source": "measured"}),
        ("rt_only", {"inference_mix": 0.6}),
    ],
)
@pytest.mark.parametrize("B", [1, 3])
def test_buffered_fast_tick_equals_the_module_path_to_float32_rounding(st_paths, variant, kw, B):
    policy = make(st_paths, variant, **kw).eval()
    q, T, c0 = torch.rand(B, 25, 8) * 2 - 1, torch.rand(B, 25, 180) * 2 - 1, torch.rand(B, 8) * 2 - 1
    runs = {}
    for name, folded, fast in (("fast", True, True), ("plan", True, False), ("module", False, False)):
        policy.folded_tick, policy.fast_tick = folded, fast
        runs[name] = _ticks(policy, q, T, c0 if B == 3 else None)  # B = 3 starts from a recorded command
    torch.testing.assert_close(runs["fast"], runs["module"], rtol=1e-4, atol=2e-5)
    torch.testing.assert_close(runs["plan"], runs["module"], rtol=1e-4, atol=2e-5)


def test_fast_tick_returns_new_tensors_and_follows_weight_changes_mid_episode(st_paths):
    policy = make(st_paths, "rt_self").eval()
    q, T = torch.rand(1, 6, 8) * 2 - 1, torch.rand(1, 6, 180) * 2 - 1
    runs = []
    for fast in (True, False):
        policy.fast_tick = fast
        policy.folded_tick = fast
        policy.reset()
        bias = policy.decoder[0].bias.detach().clone()
        acts = []
        for t in range(6):
            if t == 3:  # weights change mid-episode (a training step): the next tick uses them, state kept
                with torch.no_grad():
                    policy.decoder[0].bias.add_(0.3)
            acts.append(policy.select_action({"observation.state": q[:, t], "observation.tactile": T[:, t]}))
        kept = [a.clone() for a in acts]
        policy.select_action({"observation.state": q[:, 0], "observation.tactile": T[:, 0]})
        for a, k in zip(acts, kept):  # an action handed out earlier is not overwritten by later ticks
            assert torch.equal(a, k)
        runs.append(torch.stack(acts))
        with torch.no_grad():
            policy.decoder[0].bias.copy_(bias)
    torch.testing.assert_close(runs[0], runs[1], rtol=1e-4, atol=1e-5)


def test_fast_tick_refuses_a_batch_size_change_within_an_episode(st_paths):
    policy = make(st_paths, "rt_self").eval()
    policy.select_action({"observation.state": torch.zeros(1, 8), "observation.tactile": torch.zeros(1, 180)})
    with pytest.raises(ValueError, match="reset"):
        policy.select_action({"observation.state": torch.zeros(2, 8), "observation.tactile": torch.zeros(2, 180)})
    policy.reset()
    assert policy.select_action(
        {"observation.state": torch.zeros(2, 8), "observation.tactile": torch.zeros(2, 180)}
    ).shape == (
        2,
        8,
    )


def test_tasa_processors_equal_lerobots_stock_steps(st_paths):
    import numpy as np
    from lerobot.processor import make_default_pre_post_processors

    from tasa_data.policies.processor_tasa_motion import make_tasa_motion_pre_post_processors
    from tasa_data.policies.training import policy_features

    policy = make(st_paths, "rt_self")
    cfg = policy.config

    class _Arrays:
        n_joints, n_tactile = 8, 180

    cfg.input_features, cfg.output_features = policy_features(_Arrays())  # type: ignore[arg-type]
    lo = np.linspace(-0.5, 0.2, 8)
    hi = lo + np.linspace(0.5, 2.0, 8)
    hi[2] = lo[2]  # a constant joint: lerobot maps it to -1
    stats: dict = {
        "observation.state": {"min": lo, "max": hi},
        "action": {"min": lo, "max": hi},
        "observation.tactile": {"min": np.full(180, 3.0), "max": np.full(180, 300.0)},
    }
    pre, post = make_tasa_motion_pre_post_processors(cfg, dataset_stats=stats)
    stock_pre, stock_post = make_default_pre_post_processors(cfg, stats)
    for _ in range(3):  # the second and later calls run on the cached constants
        obs = {"observation.state": torch.rand(8) * 3 - 1, "observation.tactile": torch.rand(180) * 300}
        obs["observation.state"][2] = float(lo[2])
        got, want = pre(obs), stock_pre(obs)
        for key in obs:
            torch.testing.assert_close(got[key], want[key], rtol=1e-6, atol=1e-6)
        assert torch.all(got["observation.state"][:, 2] == -1.0)
        act = torch.rand(1, 8) * 2 - 1
        torch.testing.assert_close(post(act), stock_post(act), rtol=1e-6, atol=1e-6)
    # lerobot's hotswap_stats (new statistics on a copy of the pipeline) is not hidden by the cached constants
    from lerobot.processor import hotswap_stats

    moved = {k: {"min": v["min"] + 1.0, "max": v["max"] + 2.0} for k, v in stats.items()}
    obs = {"observation.state": torch.rand(8), "observation.tactile": torch.rand(180) * 300}
    got, want = hotswap_stats(pre, moved)(obs), hotswap_stats(stock_pre, moved)(obs)
    for key in obs:
        torch.testing.assert_close(got[key], want[key], rtol=1e-6, atol=1e-6)


def test_fast_tick_works_under_inference_mode_and_after_it(st_paths):
    policy = make(st_paths, "rt_self").eval()
    frame = {"observation.state": torch.rand(1, 8), "observation.tactile": torch.rand(1, 180)}
    with torch.inference_mode():  # lerobot-eval's context: the buffers are made here
        a1 = policy.select_action(frame)
    a2 = policy.select_action(frame)  # and updated in place outside it
    policy.fast_tick = policy.folded_tick = False
    policy.reset()
    torch.testing.assert_close(torch.cat([a1, a2]), torch.cat([policy.select_action(frame) for _ in range(2)]))
