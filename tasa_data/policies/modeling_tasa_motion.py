"""The TaSA motion LSTM (phase 2): next tactile, next joints and next command from q_t, s_hat_t and T_t.

A frozen self-touch FCN (copied in from a tasa_selftouch checkpoint, no gradient, always in eval mode)
closes the loop: s_hat_{t+1} = FCN(q_hat_{t+1}, command), a differentiable forward model of self-contact.
Batches are lerobot-normalised sequences (B, L, dim); `select_action` runs one tick at a time at 10 Hz and
keeps the recurrent state across calls until `reset()`.
"""

from __future__ import annotations

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

from tasa_data.policies.configuration_tasa_motion import TasaMotionConfig
from tasa_data.policies.configuration_tasa_selftouch import ACTION_KEY, STATE_KEY, TACTILE_KEY, TasaSelftouchConfig
from tasa_data.policies.modeling_tasa_selftouch import TasaSelftouchPolicy
from tasa_data.policies.scaling import MinMaxScaler

PAD_KEY = f"{STATE_KEY}_is_pad"


def _masked_mse(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    w = mask.unsqueeze(-1).to(pred.dtype)
    return ((pred - target) ** 2 * w).sum() / (w.sum() * pred.shape[-1]).clamp_min(1.0)


def _batched(x: Tensor) -> Tensor:
    return x.unsqueeze(0) if x.dim() == 1 else x


class TasaMotionPolicy(PreTrainedPolicy):
    """Motion LSTM as a lerobot policy: forward -> (loss, metrics); select_action -> next command."""

    config_class = TasaMotionConfig
    name = "tasa_motion"

    def __init__(self, config: TasaMotionConfig, dataset_stats: dict | None = None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        p = config.profile
        self.n_joints, self.n_tactile = p.n_joints, p.n_tactile
        stats = dataset_stats or {}
        self.state_scaler = MinMaxScaler(self.n_joints, stats.get(STATE_KEY), STATE_KEY)
        self.tactile_scaler = MinMaxScaler(self.n_tactile, stats.get(TACTILE_KEY), TACTILE_KEY)
        self.action_scaler = MinMaxScaler(self.n_joints, stats.get(ACTION_KEY), ACTION_KEY)
        self.cell = nn.LSTMCell(config.input_dim, config.hidden_dim)
        self.decoder = nn.Sequential(
            nn.Linear(config.hidden_dim, config.decoder_dim),
            nn.ReLU(),
            nn.Linear(config.decoder_dim, config.output_dim),
        )
        self.selftouch: TasaSelftouchPolicy | None = self._make_selftouch() if config.uses_selftouch else None
        self.reset()

    # ----- the frozen self-touch model -----
    def _make_selftouch(self) -> TasaSelftouchPolicy:
        cfg = self.config
        if cfg.selftouch_encoder_dims is None:
            if not cfg.selftouch_path:
                raise ValueError(
                    f"tasa_motion variant {cfg.variant!r} needs a trained self-touch model: pass "
                    "--policy.selftouch_path=<tasa_selftouch pretrained_model folder>"
                )
            st = TasaSelftouchPolicy.from_pretrained(cfg.selftouch_path, device="cpu")
            st_cfg = st.config
            if (st_cfg.profile.n_joints, st_cfg.profile.n_tactile) != (self.n_joints, self.n_tactile):
                raise ValueError(
                    f"self-touch checkpoint {cfg.selftouch_path} is for {st_cfg.profile.n_joints} joints / "
                    f"{st_cfg.profile.n_tactile} tactile values, this motion policy for {self.n_joints} / "
                    f"{self.n_tactile}: check the hand profile of both datasets"
                )
            cfg.selftouch_encoder_dims = list(st_cfg.encoder_dims)
            cfg.selftouch_decoder_dims = list(st_cfg.decoder_dims or [])
            cfg.selftouch_pairing = st_cfg.pairing
        else:
            # Restoring a motion checkpoint: the FCN weights come with it, only its shape is needed here.
            st_cfg = TasaSelftouchConfig(
                device="cpu",
                handedness=cfg.handedness,
                active_fingers=list(cfg.active_fingers),
                taxel_rows=list(cfg.taxel_rows),
                encoder_dims=list(cfg.selftouch_encoder_dims),
                decoder_dims=list(cfg.selftouch_decoder_dims or []),
                pairing=cfg.selftouch_pairing or "prev",
            )
            st = TasaSelftouchPolicy(st_cfg)
        st.requires_grad_(False)
        st.eval()
        return st

    def train(self, mode: bool = True) -> TasaMotionPolicy:
        super().train(mode)
        if self.selftouch is not None:
            self.selftouch.eval()  # frozen: dropout stays off whatever mode the motion model is in
        return self

    def selftouch_of(self, q: Tensor, command: Tensor) -> Tensor:
        """s_hat in this policy's tactile scale from q and command in this policy's joint scales."""
        st = self.selftouch
        assert st is not None
        q_st = st.state_scaler.normalize(self.state_scaler.unnormalize(q))
        c_st = st.action_scaler.normalize(self.action_scaler.unnormalize(command))
        s_st, _ = st.predict_normalized(q_st, c_st)
        return self.tactile_scaler.normalize(st.tactile_scaler.unnormalize(s_st))

    # ----- one tick and whole sequences -----
    def build_input(self, q: Tensor, tactile: Tensor, s_hat: Tensor | None) -> Tensor:
        v = self.config.variant
        if v == "rt_only":
            return torch.cat([q, tactile], dim=-1)
        assert s_hat is not None
        if v == "rt_self":
            return torch.cat([q, s_hat, tactile], dim=-1)
        return torch.cat([q, tactile, tactile - s_hat], dim=-1)

    def split(self, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(T_hat_{t+1}, q_hat_{t+1}, q_hat_cmd_{t+1}) from a decoder output."""
        nt, n = self.n_tactile, self.n_joints
        return y[..., :nt], y[..., nt : nt + n], y[..., nt + n :]

    def _paired(self, cmd_prev: Tensor, cmd_same: Tensor) -> Tensor:
        return cmd_same if self.config.selftouch_pairing == "same" else cmd_prev

    def rollout(
        self,
        q: Tensor,
        tactile: Tensor,
        command: Tensor,
        mix: float = 1.0,
        noise_std: float = 0.0,
    ) -> Tensor:
        """Decoder outputs (B, L, out) over a sequence; `command` is (B, L+1, n) with command[:, k] = action[k-1].

        mix = 1 feeds the sensors (teacher forcing); mix < 1 blends in the model's own previous predictions,
        mix = 0 is a free-running closed loop after the first tick.
        """
        B, L, _ = q.shape
        if noise_std > 0:
            q = q + noise_std * torch.randn_like(q)
            tactile = tactile + noise_std * torch.randn_like(tactile)
        closed_selftouch = self.config.uses_selftouch and self.config.selftouch_source == "predicted"
        if mix >= 1.0 and not closed_selftouch:
            return self._rollout_fused(q, tactile, command)
        h = q.new_zeros(B, self.config.hidden_dim)
        c = q.new_zeros(B, self.config.hidden_dim)
        outs = []
        q_pred: Tensor | None = None
        t_pred: Tensor | None = None
        c_pred: Tensor | None = None
        s_next: Tensor | None = None
        for t in range(L):
            q_in, t_in = q[:, t], tactile[:, t]
            if t > 0 and mix < 1.0:
                assert q_pred is not None and t_pred is not None  # predicted at t - 1
                q_in = mix * q_in + (1 - mix) * q_pred
                t_in = mix * t_in + (1 - mix) * t_pred
            s_in = None
            if self.config.uses_selftouch:
                if t == 0 or not closed_selftouch:
                    s_in = self.selftouch_of(q_in, self._paired(command[:, t], command[:, t + 1]))
                else:
                    s_in = s_next
            h, c = self.cell(self.build_input(q_in, t_in, s_in), (h, c))
            y = self.decoder(h)
            outs.append(y)
            prev_c_pred = c_pred
            t_pred, q_pred, c_pred = self.split(y)
            if closed_selftouch:
                # The command paired with q_{t+1}: action[t] (prev) or the new command, in force at t+1 (same).
                in_force = command[:, t + 1]
                if prev_c_pred is not None and mix < 1.0:
                    in_force = mix * in_force + (1 - mix) * prev_c_pred
                s_next = self.selftouch_of(q_pred, self._paired(in_force, c_pred))
        return torch.stack(outs, dim=1)

    def _rollout_fused(self, q: Tensor, tactile: Tensor, command: Tensor) -> Tensor:
        """Teacher forcing with sensor-only inputs: every input is known, so one fused LSTM call does it."""
        s_hat = None
        if self.config.uses_selftouch:
            s_hat = self.selftouch_of(q, self._paired(command[:, :-1], command[:, 1:]))
        x = self.build_input(q, tactile, s_hat)
        B = x.shape[0]
        h0 = x.new_zeros(1, B, self.config.hidden_dim)
        cell = self.cell
        out, _, _ = torch._VF.lstm(
            x, (h0, h0), [cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh], True, 1, 0.0, self.training,
            False, True,
        )  # fmt: skip
        return self.decoder(out)

    # ----- lerobot policy API -----
    def _sequence_batch(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        q, tactile, command = batch[STATE_KEY], batch[TACTILE_KEY], batch[ACTION_KEY]
        if q.dim() == 2:  # one frame per sample: a sequence of length 1 cannot give next-step targets
            raise ValueError("tasa_motion.forward needs sequences (B, L, dim); check observation_delta_indices")
        L = q.shape[1]
        if command.shape[1] == L:  # no leading command: the first frame pairs with its own command
            command = torch.cat([command[:, :1], command], dim=1)
        pad = batch.get(PAD_KEY)
        valid = torch.ones(q.shape[:2], dtype=torch.bool, device=q.device) if pad is None else ~pad.bool()
        return q, tactile, command, valid

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        q, tactile, command, valid = self._sequence_batch(batch)
        cfg = self.config
        y = self.rollout(
            q,
            tactile,
            command,
            mix=cfg.train_mix if self.training else 1.0,
            noise_std=cfg.input_noise_std if self.training else 0.0,
        )
        t_hat, q_hat, c_hat = self.split(y[:, :-1])
        mask = valid[:, 1:] & valid[:, :-1]
        tactile_mse = _masked_mse(t_hat, tactile[:, 1:], mask)
        state_mse = _masked_mse(q_hat, q[:, 1:], mask)
        action_mse = _masked_mse(c_hat, command[:, 2:], mask)
        loss = (
            cfg.tactile_loss_weight * tactile_mse
            + cfg.state_loss_weight * state_mse
            + cfg.action_loss_weight * action_mse
        )
        metrics = {
            "tactile_mse": float(tactile_mse.detach()),
            "state_mse": float(state_mse.detach()),
            "action_mse": float(action_mse.detach()),
        }
        return loss, metrics

    def reset(self) -> None:
        """Clear the recurrent state and the closed-loop memory (call at the start of every episode)."""
        self._hc: tuple[Tensor, Tensor] | None = None
        self._last: dict[str, Tensor] | None = None
        self._s_next: Tensor | None = None
        self._in_force: Tensor | None = None

    @torch.no_grad()
    def predict_step(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """One 10 Hz tick: normalised q_t, T_t (and optionally the command in force) -> next-step predictions.

        Returns normalised `action` (q_hat_cmd_{t+1}, the command to send), `tactile` (T_hat_{t+1}) and
        `state` (q_hat_{t+1}); the recurrent state carries over to the next call until `reset()`.
        """
        q = _batched(batch[STATE_KEY])
        tactile = _batched(batch[TACTILE_KEY])
        cfg = self.config
        in_force = batch.get(ACTION_KEY)
        in_force = _batched(in_force) if in_force is not None else self._in_force
        if in_force is None:
            in_force = q  # first tick without a recorded command: the hand is taken to be at its target
        if self._last is not None and cfg.inference_mix < 1.0:
            a = cfg.inference_mix
            q = a * q + (1 - a) * self._last["state"]
            tactile = a * tactile + (1 - a) * self._last["tactile"]
        s_in = None
        if cfg.uses_selftouch:
            s_in = self._s_next if self._s_next is not None else self.selftouch_of(q, in_force)
        if self._hc is None:
            zeros = q.new_zeros(q.shape[0], cfg.hidden_dim)
            self._hc = (zeros, zeros)
        h, c = self.cell(self.build_input(q, tactile, s_in), self._hc)
        self._hc = (h, c)
        t_hat, q_hat, c_hat = self.split(self.decoder(h))
        if cfg.uses_selftouch:
            self._s_next = (
                self.selftouch_of(q_hat, self._paired(in_force, c_hat)) if cfg.selftouch_source == "predicted" else None
            )
        self._in_force = c_hat  # sent now, so it is the command in force at the next tick
        self._last = {"action": c_hat, "tactile": t_hat, "state": q_hat}
        return self._last

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The next commanded joints (normalised; the postprocessor turns them into rad)."""
        return self.predict_step(batch)["action"]

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.select_action(batch).unsqueeze(1)

    def last_prediction_physical(self) -> dict[str, Tensor] | None:
        """The last tick's predictions in rad and tactile counts (None before the first call)."""
        if self._last is None:
            return None
        return {
            "action": self.action_scaler.unnormalize(self._last["action"]),
            "tactile": self.tactile_scaler.unnormalize(self._last["tactile"]),
            "state": self.state_scaler.unnormalize(self._last["state"]),
        }

    def get_optim_params(self) -> list:
        return [p for p in self.parameters() if p.requires_grad]
