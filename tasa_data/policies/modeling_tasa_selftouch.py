"""The TaSA self-touch FCN (phase 1): predicts the self-touch tactile s_hat_t from q_t and the paired command.

Works on lerobot-normalised batches (MIN_MAX, [-1, 1]); targets are shifted to [0, 1] because the final
GELU of Table I cannot go below about -0.17. The statistics it was trained with live in its own buffers,
so `predict_physical` maps radians to tactile counts without a processor.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

import tasa_data.policies.processor_steps  # noqa: F401  (registers the processor steps its checkpoints name)
from tasa_data.policies.configuration_tasa_selftouch import (
    ACTION_KEY,
    STATE_KEY,
    TACTILE_KEY,
    TasaSelftouchConfig,
)
from tasa_data.policies.fused_fcn import TableIFCN
from tasa_data.policies.scaling import MinMaxScaler, from_unit, to_unit


class SelftouchFCN(TableIFCN):
    """Linear + GELU layers, dropout after each encoder layer, a GELU on the output too (Table I).

    The layers are `TableIFCN`'s (built without lerobot, so tasa-train can start before lerobot loads).
    """


def paired_command(action: Tensor, pairing: str) -> Tensor:
    """The command paired with q_t from a batch's action.

    (B, 2, n) is lerobot's [action[t], action[t+1]] (pairing "same"): "same" takes action[t+1], "prev"
    action[t]. (B, n) is already the paired command (action[t] under "prev", as lerobot hands it).
    """
    if action.dim() == 3:
        return action[:, 1] if pairing == "same" and action.shape[1] > 1 else action[:, 0]
    return action


class TasaSelftouchPolicy(PreTrainedPolicy):
    """Self-touch FCN as a lerobot policy: forward -> (loss, metrics); select_action -> s_hat (counts)."""

    config_class = TasaSelftouchConfig
    name = "tasa_selftouch"

    def __init__(self, config: TasaSelftouchConfig, dataset_stats: dict | None = None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        p = config.profile
        self.n_joints, self.n_tactile = p.n_joints, p.n_tactile
        self.fcn = SelftouchFCN(
            config.input_dim, config.output_dim, config.encoder_dims, config.decoder_dims, config.dropout
        )
        stats = dataset_stats or {}
        self.state_scaler = MinMaxScaler(self.n_joints, stats.get(STATE_KEY), STATE_KEY)
        self.tactile_scaler = MinMaxScaler(self.n_tactile, stats.get(TACTILE_KEY), TACTILE_KEY)
        self.action_scaler = MinMaxScaler(self.n_joints, stats.get(ACTION_KEY), ACTION_KEY)

    # ----- model -----
    def predict_normalized(self, state: Tensor, command: Tensor) -> tuple[Tensor, Tensor]:
        """(s_hat, aux) in the normalised [-1, 1] scale of the training data, from normalised q_t and command."""
        y = from_unit(self.fcn(torch.cat([state, command], dim=-1)))
        return y[..., : self.n_tactile], y[..., self.n_tactile :]

    def loss_terms(self, state: Tensor, tactile: Tensor, command: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(total, tactile MSE, aux MSE), targets in [0, 1]."""
        y = self.fcn(torch.cat([state, command], dim=-1))
        tactile_mse = nn.functional.mse_loss(y[:, : self.n_tactile], to_unit(tactile))
        aux = self.config.aux_target
        if aux == "none":
            aux_mse = torch.zeros((), device=y.device)
        else:
            aux_ref = state if aux == "state" else command
            aux_mse = nn.functional.mse_loss(y[:, self.n_tactile :], to_unit(aux_ref))
        total = self.config.tactile_loss_weight * tactile_mse + self.config.aux_loss_weight * aux_mse
        return total, tactile_mse, aux_mse

    # ----- lerobot policy API -----
    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        command = paired_command(batch[ACTION_KEY], self.config.pairing)
        total, tactile_mse, aux_mse = self.loss_terms(batch[STATE_KEY], batch[TACTILE_KEY], command)
        return total, {"tactile_mse": float(tactile_mse.detach()), "aux_mse": float(aux_mse.detach())}

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """s_hat_t in tactile counts for a normalised frame (state, and the paired command in `action`).

        Without an `action` entry the measured joints stand in for the command (a hand at rest tracks its target).
        """
        state = batch[STATE_KEY]
        state = state.unsqueeze(0) if state.dim() == 1 else state
        command = batch.get(ACTION_KEY)
        command = state if command is None else paired_command(command, self.config.pairing)
        command = command.unsqueeze(0) if command.dim() == 1 else command
        s_hat, _ = self.predict_normalized(state, command)
        return self.tactile_scaler.unnormalize(s_hat)

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.select_action(batch).unsqueeze(1)

    @torch.no_grad()
    def predict_physical(self, q: Tensor, command: Tensor) -> tuple[Tensor, Tensor]:
        """(s_hat counts, auxiliary output in its own units) from joints and command in rad, no processor needed."""
        s_hat, aux = self.predict_normalized(self.state_scaler.normalize(q), self.action_scaler.normalize(command))
        aux_scaler = self.action_scaler if self.config.aux_target == "command" else self.state_scaler
        return self.tactile_scaler.unnormalize(s_hat), aux_scaler.unnormalize(aux)

    def reset(self) -> None:
        """Stateless: nothing to clear between episodes."""

    def get_optim_params(self) -> Iterator[nn.Parameter]:
        return self.fcn.parameters()
