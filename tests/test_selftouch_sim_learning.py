"""The self-touch FCN learns simulated self-touch: held-out r on self-contact segments above a modest bar.

A regression guard for phase 1 on the MuJoCo world. It covers the generator's self-touch episodes, min-max
statistics from the training episodes, the policy's scalers and the [0, 1] targets of its final GELU, the
fused step tasa-train uses (Table I, Adam lr 1e-3, batch 100, dropout 0.2), the `prev` pairing as the
evaluation applies it, and the evaluation's own r (the summed trace per tip on ground-truth contact
segments). The training tensors are built here as `training.selftouch_tensors` builds them, not through it.
The full-size figure (200 episodes, r 0.965 / 0.961 at 100 epochs) is in docs/training.md, "Measured on the
simulated world". Here 9 short training episodes and 2000 steps give 0.811 (index) and 0.744 (thumb).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tasa_data.evaluation.metrics import SelfTouchEpisode, contact_mask_from_ground_truth, selftouch_metrics
from tasa_data.evaluation.policy_io import selftouch_predictor_from_policy
from tasa_data.hand import DEFAULT_PROFILE as P
from tasa_data.policies.configuration_tasa_selftouch import ACTION_KEY, STATE_KEY, TACTILE_KEY, TasaSelftouchConfig
from tasa_data.policies.fused_fcn import FusedFCNTrainer
from tasa_data.policies.modeling_tasa_selftouch import TasaSelftouchPolicy
from tasa_data.policies.scaling import minmax_stats, to_unit
from tasa_data.sim.generate import generate_batch

N_EPISODES, N_TEST, STEPS = 12, 3, 300
TRAIN_STEPS, BATCH, CHUNK = 2000, 100, 25
R_BAR = 0.6


@pytest.fixture(scope="module")
def episodes():
    return generate_batch("self_touch", list(range(300, 300 + N_EPISODES)), steps=STEPS)


def _stack(eps, key: str) -> torch.Tensor:
    return torch.as_tensor(np.concatenate([e.frames[key] for e in eps]))


def test_fcn_learns_held_out_simulated_selftouch(episodes):
    torch.manual_seed(0)
    train, test = episodes[:-N_TEST], episodes[-N_TEST:]
    q, cmd, tac = (_stack(train, k) for k in (STATE_KEY, ACTION_KEY, TACTILE_KEY))
    stats = {STATE_KEY: minmax_stats(q.numpy()), ACTION_KEY: minmax_stats(cmd.numpy())}
    stats[TACTILE_KEY] = minmax_stats(tac.numpy())
    config = TasaSelftouchConfig(device="cpu", push_to_hub=False)  # the paper's defaults, pairing prev
    config.set_profile(P)
    policy = TasaSelftouchPolicy(config, dataset_stats=stats)
    # What tasa-train feeds its step: X = [q_t, action[t]] in [-1, 1], Y = [T_t, q_t] in [0, 1].
    qn = policy.state_scaler.normalize(q)
    X = torch.cat([qn, policy.action_scaler.normalize(cmd)], dim=1)
    Y = torch.cat([to_unit(policy.tactile_scaler.normalize(tac)), to_unit(qn)], dim=1)
    colw = torch.cat([torch.full((P.n_tactile,), 1.0 / P.n_tactile), torch.full((P.n_joints,), 1.0 / P.n_joints)])
    trainer = FusedFCNTrainer(policy.fcn, colw, config.dropout, lr=config.optimizer_lr)
    gen = torch.Generator().manual_seed(0)
    for _ in range(TRAIN_STEPS // CHUNK):
        trainer.run(X, Y, torch.randint(0, X.shape[0], (CHUNK, BATCH), generator=gen), gen)
    trainer.write_to(policy.fcn)
    policy.eval()

    predict = selftouch_predictor_from_policy(policy)
    evaluated = []
    for k, e in enumerate(test):
        rt = e.frames[TACTILE_KEY].astype(np.float64)
        mask = contact_mask_from_ground_truth(e.ground_truth, P, rt.shape[0])
        pred = predict(e.frames[STATE_KEY], e.frames[ACTION_KEY])
        evaluated.append(SelfTouchEpisode(k, rt, pred, mask, "ground_truth"))
    tips = selftouch_metrics(evaluated, P, n_boot=0)
    r = {tip: tips[tip]["r_sum"]["r"] for tip in P.tip_names}
    print({tip: round(v, 3) for tip, v in r.items()})
    assert all(tips[tip]["r_sum"]["n_segments"] >= 3 for tip in P.tip_names)
    for tip in P.tip_names:
        assert r[tip] > R_BAR, f"{tip}: held-out r {r[tip]:.3f} on self-contact segments (bar {R_BAR})"
