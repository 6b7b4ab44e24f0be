"""The TaSA motion LSTM (phase 2): next tactile, next joints and next command from q_t, s_hat_t and T_t.

A frozen self-touch FCN (copied in from a tasa_selftouch checkpoint, no gradient, always in eval mode)
closes the loop: s_hat_{t+1} = FCN(q_hat_{t+1}, the command in force at t+1), a differentiable forward model
of self-contact. The command in force at t+1 is the one emitted at tick t: the policy's own q_hat_cmd_{t+1},
in training as at inference (the paper's s_hat_{t+1} = f(q_hat_{t+1}, q_hat_des)); `selftouch_command=recorded`
feeds the demonstration's action[t+1] while training instead.
Batches are lerobot-normalised sequences (B, L, dim); `select_action` runs one tick at a time at 10 Hz and
keeps the recurrent state across calls until `reset()`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from scipy.special import erf
from torch import Tensor, nn

import tasa_data.policies.processor_steps  # noqa: F401  (registers the processor steps its checkpoints name)
from tasa_data.policies.configuration_tasa_motion import TasaMotionConfig
from tasa_data.policies.configuration_tasa_selftouch import ACTION_KEY, STATE_KEY, TACTILE_KEY, TasaSelftouchConfig
from tasa_data.policies.modeling_tasa_selftouch import TasaSelftouchPolicy
from tasa_data.policies.scaling import MinMaxScaler, from_unit

PAD_KEY = f"{STATE_KEY}_is_pad"
# 0-d float32 constants: the cheapest scalar operand of a numpy ufunc
_SQRT_HALF, _HALF, _ONE, _ZERO = (np.array(v, np.float32) for v in (math.sqrt(0.5), 0.5, 1.0, 0.0))
log = logging.getLogger(__name__)


def _masked_mse(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    w = mask.unsqueeze(-1).to(pred.dtype)
    return ((pred - target) ** 2 * w).sum() / (w.sum() * pred.shape[-1]).clamp_min(1.0)


def _batched(x: Tensor) -> Tensor:
    return x.unsqueeze(0) if x.dim() == 1 else x


def _affine(fn: Callable[[Tensor], Tensor], like: Tensor) -> tuple[Tensor, Tensor]:
    """(scale, shift) of an elementwise affine map, read off at 0 and 1 (the min-max scalers are affine)."""
    zero = fn(torch.zeros_like(like))
    return fn(torch.ones_like(like)) - zero, zero


class _InferencePlan:
    """Detached weights of one tick with the scaler chains folded in (built once, rebuilt if weights change).

    The FCN's input scaling (this policy's joint scales -> the FCN's) is folded into its first layer, and its
    output chain (from_unit, the FCN's tactile scale -> this policy's) into one (scale, shift): a tick is
    then about 20 tensor ops with no module calls.
    """

    def __init__(self, policy: TasaMotionPolicy) -> None:
        cell = policy.cell
        self.lstm = (cell.weight_ih.detach(), cell.weight_hh.detach(), cell.bias_ih.detach(), cell.bias_hh.detach())
        w = cell.weight_ih
        self.cpu_float32 = w.device.type == "cpu" and w.dtype == torch.float32  # what _FastTick runs on
        lins = [m for m in policy.decoder if isinstance(m, nn.Linear)]
        self.dec = [(m.weight.detach(), m.bias.detach()) for m in lins]
        self.fcn: list[tuple[Tensor, Tensor]] = []
        st = policy.selftouch
        if st is None:
            return
        n, nt = policy.n_joints, policy.n_tactile
        ref = policy.state_scaler.min.detach()
        a_q, b_q = _affine(lambda x: st.state_scaler.normalize(policy.state_scaler.unnormalize(x)), ref)
        a_c, b_c = _affine(lambda x: st.action_scaler.normalize(policy.action_scaler.unnormalize(x)), ref)
        layers = [(m.weight.detach(), m.bias.detach()) for m in st.fcn.linears()]
        w1, b1 = layers[0]
        w1q, w1c = w1[:, :n], w1[:, n:]
        self.fcn.append((torch.cat([w1q * a_q, w1c * a_c], dim=1), b1 + w1q @ b_q + w1c @ b_c))
        self.fcn += layers[1:-1]
        w_out, b_out = layers[-1]
        self.fcn.append((w_out[:nt], b_out[:nt]))  # only s_hat: the auxiliary output is not used here
        t_ref = policy.tactile_scaler.min.detach()
        self.s_scale, self.s_shift = _affine(
            lambda g: policy.tactile_scaler.normalize(st.tactile_scaler.unnormalize(from_unit(g))), t_ref
        )

    def selftouch(self, q: Tensor, command: Tensor) -> Tensor:
        """s_hat in the motion policy's tactile scale (= policy.selftouch_of, eval mode, no grad)."""
        h = torch.cat([q, command], dim=-1)
        for w, b in self.fcn:
            h = nn.functional.gelu(torch.addmm(b, h, w.t()))
        return torch.addcmul(self.s_shift, h, self.s_scale)

    def decode(self, h: Tensor) -> Tensor:
        (w1, b1), (w2, b2) = self.dec
        return torch.addmm(b2, torch.relu(torch.addmm(b1, h, w1.t())), w2.t())


class _FastTick:
    """One tick on preallocated CPU float32 buffers: torch GEMMs (MKL, torch's thread setting), numpy in place.

    The plan's arithmetic rearranged so that a steady tick is 7 `torch.addmm` and about 25 numpy ufunc calls
    on views made once, with one new tensor (the decoder output, which the caller keeps): torch's dispatch
    costs several microseconds per small op, a numpy ufunc about one, and torch's GELU goes through oneDNN
    (about 25 us at these sizes). Rearrangements, each exact or to float32 rounding:
    - The LSTM input [q, s_hat, T] (or [q, T, T - s_hat]) and h share one buffer [q | T | g | h], and the four
      weight blocks one matrix: the gates are one GEMM. s_hat = s_scale * gelu + s_shift is folded into the
      weights, so the FCN's last layer writes straight into that buffer.
    - Gate rows are reordered to (i, f, o, g) with the sigmoid rows halved: sigmoid(x) = (1 + tanh(x / 2)) / 2,
      so one tanh covers all four gates.
    - GELU is computed as 2 gelu(z) = z (1 + erf(z / sqrt 2)) (scipy's float32 erf) and the factor 1/2 moved
      into the next layer's weights (a power of two: exact).
    The recurrent state (h, c) and the next tick's FCN output live in the buffers.
    """

    def __init__(self, policy: TasaMotionPolicy, plan: _InferencePlan, batch: int) -> None:
        cfg = policy.config
        n, nt, H = policy.n_joints, policy.n_tactile, cfg.hidden_dim
        self.n, self.nt, self.H, self.batch = n, nt, H, batch
        self.uses_selftouch = cfg.uses_selftouch
        self.predicted = cfg.uses_selftouch and cfg.selftouch_source == "predicted"
        w_ih, w_hh, b_ih, b_hh = plan.lstm
        w_q = w_ih[:, :n]
        bias = b_ih + b_hh
        blocks = [w_q]
        if cfg.variant == "rt_only":  # x = [q, T]
            blocks.append(w_ih[:, n : n + nt])
        else:
            if cfg.variant == "rt_self":  # x = [q, s, T]
                w_s, w_t = w_ih[:, n : n + nt], w_ih[:, n + nt :]
            else:  # rt_ext, x = [q, T, T - s]: W_T T + W_E (T - s) = (W_T + W_E) T - W_E s
                w_e = w_ih[:, n + nt :]
                w_s, w_t = -w_e, w_ih[:, n : n + nt] + w_e
            # s = s_scale * gelu + s_shift and the buffer holds 2 gelu
            blocks += [w_t, w_s * (plan.s_scale * 0.5)]
            bias = bias + w_s @ plan.s_shift
        blocks.append(w_hh)
        order = torch.cat([torch.arange(0, 2 * H), torch.arange(3 * H, 4 * H), torch.arange(2 * H, 3 * H)])
        half = torch.ones(4 * H, 1)
        half[: 3 * H] = 0.5
        w_all = (torch.cat(blocks, dim=1)[order] * half).contiguous()
        self.w_all_t, self.b_all = w_all.t(), (bias[order] * half[:, 0]).contiguous()
        (w1, b1), (w2, b2) = plan.dec
        self.w1_t, self.b1, self.w2_t, self.b2 = w1.t(), b1, w2.t(), b2
        self.fcn = [(w.t() if k == 0 else (w * 0.5).t(), b) for k, (w, b) in enumerate(plan.fcn)]
        K = n + nt + (nt if self.uses_selftouch else 0) + H
        f32 = np.float32
        self.xh = np.zeros((batch, K), f32)
        self.xh_t = torch.from_numpy(self.xh)
        self.x_q, self.x_t = self.xh[:, :n], self.xh[:, n : n + nt]
        self.x_q_t, self.x_t_t = self.xh_t[:, :n], self.xh_t[:, n : n + nt]
        self.h, self.h_t = self.xh[:, K - H :], self.xh_t[:, K - H :]
        self.gates = np.zeros((batch, 4 * H), f32)
        self.gates_t = torch.from_numpy(self.gates)
        g = self.gates
        self.sig, self.g_i, self.g_f = g[:, : 3 * H], g[:, :H], g[:, H : 2 * H]
        self.g_o, self.g_g = g[:, 2 * H : 3 * H], g[:, 3 * H :]
        self.c = np.zeros((batch, H), f32)
        self.tmp_h = np.zeros((batch, H), f32)
        self.d1 = np.zeros((batch, w1.shape[0]), f32)
        self.d1_t = torch.from_numpy(self.d1)
        self.fcn_in_t = torch.from_numpy(np.zeros((batch, 2 * n), f32))
        # FCN layer outputs: the hidden ones in their own buffers, the last one in the LSTM input's g block
        outs: list[np.ndarray] = [np.zeros((batch, w.shape[0]), f32) for w, _ in plan.fcn[:-1]]
        if self.uses_selftouch:
            outs.append(self.xh[:, n + nt : n + 2 * nt])
        self.fcn_out = [(o, torch.from_numpy(o) if o.base is None else self.xh_t[:, n + nt : n + 2 * nt]) for o in outs]
        self.fcn_tmp = [np.zeros(o.shape, f32) for o in outs]
        self.g_valid = False  # the g block holds this tick's FCN output (computed at the end of the last tick)

    def copy_state(self, other: _FastTick) -> None:
        """Carry the recurrent state over from the tick this one replaces (weights changed mid-episode)."""
        self.h[...] = other.h
        self.c[...] = other.c
        if self.uses_selftouch and other.g_valid:
            self.fcn_out[-1][0][...] = other.fcn_out[-1][0]
            self.g_valid = True

    def zero_state(self) -> None:
        self.h.fill(0.0)
        self.c.fill(0.0)
        self.g_valid = False

    def _fcn(self, x: Tensor) -> None:
        """2 gelu of every FCN layer, the last into the LSTM input (x: (B, 2n) [q, command], normalised)."""
        mul, add = np.multiply, np.add
        for (w_t, b), (out, out_t), tmp in zip(self.fcn, self.fcn_out, self.fcn_tmp):
            torch.addmm(b, x, w_t, out=out_t)
            mul(out, _SQRT_HALF, out=tmp)
            erf(tmp, out=tmp)
            add(tmp, _ONE, out=tmp)
            mul(out, tmp, out=out)
            x = out_t

    def step(self, q: Tensor, tactile: Tensor, given: Tensor | None, last: Tensor | None, mix: float) -> Tensor:
        """One tick from normalised (B, n) q and (B, nt) T (`given`: the recorded command in force, if any;
        `last`: the previous tick's output); returns the decoder output (B, nt + 2n), a new tensor."""
        n, nt = self.n, self.nt
        if last is not None and mix < 1.0:
            torch.lerp(last[:, nt : nt + n], q, mix, out=self.x_q_t)
            torch.lerp(last[:, :nt], tactile, mix, out=self.x_t_t)
        else:  # torch's copy_ into the buffer's tensor view: cheaper than going through .numpy()
            self.x_q_t.copy_(q)
            self.x_t_t.copy_(tactile)
        if self.uses_selftouch and not self.g_valid:
            # the command in force: the recorded one, else the policy's last, else (first tick) q itself
            in_force = given if given is not None else self.x_q_t if last is None else last[:, nt + n :]
            self.fcn_in_t[:, :n].copy_(self.x_q_t)
            self.fcn_in_t[:, n:].copy_(in_force)
            self._fcn(self.fcn_in_t)
        mul, add, tanh = np.multiply, np.add, np.tanh
        torch.addmm(self.b_all, self.xh_t, self.w_all_t, out=self.gates_t)
        tanh(self.gates, out=self.gates)
        sig, c, h, tmp = self.sig, self.c, self.h, self.tmp_h
        mul(sig, _HALF, out=sig)
        add(sig, _HALF, out=sig)
        mul(c, self.g_f, out=c)
        mul(self.g_i, self.g_g, out=tmp)
        add(c, tmp, out=c)
        tanh(c, out=h)
        mul(h, self.g_o, out=h)
        torch.addmm(self.b1, self.h_t, self.w1_t, out=self.d1_t)
        np.maximum(self.d1, _ZERO, out=self.d1)
        y = torch.addmm(self.b2, self.d1_t, self.w2_t)
        if self.predicted:
            # s_hat_{t+1} from (q_hat_{t+1}, q_hat_cmd_{t+1}): y's last 2n columns, already in the FCN's order
            self._fcn(y[:, nt:])
        self.g_valid = self.predicted
        return y


class TasaMotionPolicy(PreTrainedPolicy):
    """Motion LSTM as a lerobot policy: forward -> (loss, metrics); select_action -> next command."""

    config_class = TasaMotionConfig
    name = "tasa_motion"
    # predict_step on the folded, detached tick weights (_InferencePlan); False runs the module path, the
    # reference the plan is tested against (and the "before" of benchmarks/bench_inference.py).
    folded_tick: bool = True
    # With folded_tick, CPU float32 ticks run on preallocated buffers (_FastTick); False keeps the plan's ops.
    # Switch either only between episodes (after reset()).
    fast_tick: bool = True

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
            from tasa_data.policies.checkpoints import load_config

            st = TasaSelftouchPolicy.from_pretrained(
                cfg.selftouch_path, config=load_config(cfg.selftouch_path), device="cpu"
            )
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
            if st_cfg.pairing == "same":
                log.warning(
                    "self-touch checkpoint %s was trained with pairing=same (the command emitted at t); the motion "
                    "model can only give it the command in force at t, one tick older: prefer pairing=prev",
                    cfg.selftouch_path,
                )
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

    def rollout(
        self,
        q: Tensor,
        tactile: Tensor,
        command: Tensor,
        mix: float = 1.0,
        noise_std: float = 0.0,
    ) -> Tensor:
        """Decoder outputs (B, L, out) over a sequence; `command` is (B, L, n) frame-aligned: command[:, t] =
        action[t], the command in force when q_t was read (the FCN's `prev` pairing).

        The FCN always gets the command in force at its tick. Under an FCN trained with pairing `same`
        (the command emitted at t) that is one tick stale: the command emitted at t is this tick's own
        output, unknown when s_hat_t is needed (feeding the recorded one would leak the tick's target).

        mix = 1 feeds the sensors (teacher forcing); mix < 1 blends in the model's own previous predictions,
        mix = 0 is a free-running closed loop after the first tick.
        """
        B, L, _ = q.shape
        if noise_std > 0:
            q = q + noise_std * torch.randn_like(q)
            tactile = tactile + noise_std * torch.randn_like(tactile)
        closed_selftouch = self.config.uses_selftouch and self.config.selftouch_source == "predicted"
        if mix >= 1.0:
            return (
                self._rollout_closed(q, tactile, command)
                if closed_selftouch
                else self._rollout_fused(q, tactile, command)
            )
        h = q.new_zeros(B, self.config.hidden_dim)
        c = q.new_zeros(B, self.config.hidden_dim)
        outs = []
        q_pred: Tensor | None = None
        t_pred: Tensor | None = None
        s_next: Tensor | None = None
        for t in range(L):
            q_in, t_in = q[:, t], tactile[:, t]
            if t > 0 and mix < 1.0:
                assert q_pred is not None and t_pred is not None  # predicted at t - 1
                q_in = mix * q_in + (1 - mix) * q_pred
                t_in = mix * t_in + (1 - mix) * t_pred
            s_in = None
            if self.config.uses_selftouch:
                s_in = self.selftouch_of(q_in, command[:, t]) if s_next is None else s_next
            h, c = self.cell(self.build_input(q_in, t_in, s_in), (h, c))
            y = self.decoder(h)
            outs.append(y)
            t_pred, q_pred, c_pred = self.split(y)
            if closed_selftouch and t + 1 < L:
                # The command in force at t+1 is the one emitted now: the model's own q_hat_cmd_{t+1} (what
                # predict_step uses), or under `recorded` action[t+1] blended with it as the sensors are.
                in_force = c_pred
                if self.config.selftouch_command == "recorded":  # this loop runs only with mix < 1
                    in_force = mix * command[:, t + 1] + (1 - mix) * c_pred
                s_next = self.selftouch_of(q_pred, in_force)
        return torch.stack(outs, dim=1)

    def _rollout_closed(self, q: Tensor, tactile: Tensor, command: Tensor) -> Tensor:
        """Teacher forcing with the closed self-touch loop: s_hat_{t+1} = FCN(q_hat_{t+1}, q_hat_cmd_{t+1})
        (under `selftouch_command=recorded`, FCN(q_hat_{t+1}, action[t+1])).

        Everything known in advance is computed for the whole sequence at once: the LSTM's input gates from
        q and T, the scaler chains (folded into the weights), under `recorded` the FCN's command half. What
        stays sequential is what depends on h: per tick one decoder layer, the FCN (its first layer folded
        with the decoder's q_hat and q_hat_cmd rows) and one `torch.lstm_cell`; the decoder's second layer
        then runs once over all ticks on the first layer's activations kept from the loop (not recomputed).
        Equals the step-by-step loop (tested); the FCN stays frozen (its weights are constants here).
        """
        st = self.selftouch
        assert st is not None
        n, nt, H = self.n_joints, self.n_tactile, self.config.hidden_dim
        B, L, _ = q.shape
        with torch.no_grad():
            plan = _InferencePlan(self)  # only its FCN part and scales are used: constants of the frozen FCN
        w1, b1 = plan.fcn[0]
        w1q, w1c = w1[:, :n], w1[:, n:]
        cell = self.cell
        w_ih = cell.weight_ih
        w_q = w_ih[:, :n]
        if self.config.variant == "rt_self":  # x = [q, s, T]
            w_s, w_t = w_ih[:, n : n + nt], w_ih[:, n + nt :]
        else:  # rt_ext, x = [q, T, T - s]: W_T T + W_E (T - s) = (W_T + W_E) T - W_E s
            w_e = w_ih[:, n + nt :]
            w_s, w_t = -w_e, w_ih[:, n : n + nt] + w_e
        w_s_g = w_s * plan.s_scale  # s = s_scale * g + s_shift, g the FCN's last GELU
        x_pre = (q @ w_q.t() + tactile @ w_t.t()) + (cell.bias_ih + cell.bias_hh + w_s @ plan.s_shift)
        (wd1, bd1), (wd2, bd2) = [(m.weight, m.bias) for m in self.decoder if isinstance(m, nn.Linear)]
        wd2q, bd2q = wd2[nt : nt + n], bd2[nt : nt + n]
        # FCN layer 1 on q_hat = its q half times the decoder's q_hat rows; on q_hat_cmd likewise
        m_fold = w1q @ wd2q
        if self.config.selftouch_command == "recorded":
            c_pre = command @ w1c.t() + (b1 + w1q @ bd2q)
        else:
            wd2c, bd2c = wd2[nt + n :], bd2[nt + n :]
            m_fold = m_fold + w1c @ wd2c
            c_pre = (b1 + w1q @ bd2q + w1c @ bd2c).expand(B, L, -1)
        rest = plan.fcn[1:]
        # unbind once: slicing x_pre[:, t] per tick would make backward add L full-size zero gradients
        x_ticks, c_ticks = x_pre.unbind(1), c_pre.unbind(1)
        h = q.new_zeros(B, H)
        c = q.new_zeros(B, H)
        hidden = []  # relu(decoder layer 1) of h_0 .. h_{L-1}: the loop needs them, the output reuses them
        for t in range(L):
            if t == 0:  # the first tick's self-touch from the measured joints
                z = torch.addmm(command[:, 0] @ w1c.t() + b1, q[:, 0], w1q.t())
            else:
                hidden.append(torch.relu(torch.addmm(bd1, h, wd1.t())))
                z = torch.addmm(c_ticks[t], hidden[-1], m_fold.t())
            g = nn.functional.gelu(z)
            for w, b in rest:
                g = nn.functional.gelu(torch.addmm(b, g, w.t()))
            h, c = torch.lstm_cell(g, (h, c), w_s_g, cell.weight_hh, x_ticks[t], None)
        hidden.append(torch.relu(torch.addmm(bd1, h, wd1.t())))
        D = wd1.shape[0]
        return torch.addmm(bd2, torch.stack(hidden, dim=1).view(B * L, D), wd2.t()).view(B, L, -1)

    def _rollout_fused(self, q: Tensor, tactile: Tensor, command: Tensor) -> Tensor:
        """Teacher forcing with sensor-only inputs: every input is known, so one fused LSTM call does it."""
        s_hat = None
        if self.config.uses_selftouch:
            s_hat = self.selftouch_of(q, command)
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
        if command.shape[1] == L + 1:  # the layout before frame-aligned commands: a leading action[-1]
            command = command[:, 1:]
        pad = batch.get(PAD_KEY)
        valid = torch.ones(q.shape[:2], dtype=torch.bool, device=q.device) if pad is None else ~pad.bool()
        return q, tactile, command, valid

    def loss_terms(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(loss, tactile MSE, state MSE, action MSE) as tensors: no host sync, so a CUDA graph can hold it."""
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
        action_mse = _masked_mse(c_hat, command[:, 1:], mask)  # q_hat_cmd_{t+1} vs action[t+1]
        loss = (
            cfg.tactile_loss_weight * tactile_mse
            + cfg.state_loss_weight * state_mse
            + cfg.action_loss_weight * action_mse
        )
        return loss, tactile_mse, state_mse, action_mse

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        loss, tactile_mse, state_mse, action_mse = self.loss_terms(batch)
        metrics = {
            "tactile_mse": float(tactile_mse.detach()),
            "state_mse": float(state_mse.detach()),
            "action_mse": float(action_mse.detach()),
        }
        return loss, metrics

    def reset(self) -> None:
        """Clear the recurrent state and the closed-loop memory (call at the start of every episode)."""
        d = self.__dict__
        d["_hc"] = None  # (h, c) of the plan and module paths
        d["_y"] = None  # the last tick's decoder output [T_hat, q_hat, q_hat_cmd] (normalised)
        d["_s_next"] = None
        d["_fresh"] = True  # the fast tick's buffers hold no state of this episode yet

    def _plan(self) -> _InferencePlan:
        """The folded tick weights, rebuilt when any parameter or buffer changed (training, loading, .to()).

        The check reads each tensor's storage and version counter (in-place updates, load_state_dict and
        .to() all change one); the tensor list itself is collected once per rebuild.
        """
        d = self.__dict__
        tensors = d.get("_plan_tensors")
        if tensors is None:
            tensors = d["_plan_tensors"] = [*self.parameters(), *self.buffers()]
        key = [(t.data_ptr(), t._version) for t in tensors]
        plan = d.get("_plan_cache")
        if plan is None or d.get("_plan_key") != key:
            d["_plan_tensors"] = tensors = [*self.parameters(), *self.buffers()]
            with torch.no_grad():
                plan = _InferencePlan(self)
            d["_plan_cache"], d["_plan_key"] = plan, [(t.data_ptr(), t._version) for t in tensors]
        return plan

    def _fast(self, plan: _InferencePlan, batch: int) -> _FastTick:
        """The buffered tick for this plan and batch size (state carried over when only the weights changed)."""
        d = self.__dict__
        fast: _FastTick | None = d.get("_fast_cache")
        if fast is not None and fast.batch == batch and d.get("_fast_plan") is plan:
            return fast
        if not d["_fresh"] and (fast is None or fast.batch != batch):
            raise ValueError(
                f"tasa_motion: batch size changed from {None if fast is None else fast.batch} to {batch} "
                "within an episode; call reset() first"
            )
        # buffers as normal tensors even when the first call is under torch.inference_mode (as lerobot-eval
        # makes it): inference tensors could not be updated in place by a later call outside it
        with torch.inference_mode(False), torch.no_grad():
            new = _FastTick(self, plan, batch)
        if fast is not None and not d["_fresh"]:
            new.copy_state(fast)
        d["_fast_cache"], d["_fast_plan"] = new, plan
        return new

    def _tick(self, batch: dict[str, Tensor]) -> Tensor:
        """One tick (see predict_step): the decoder output (B, nt + 2n), normalised; a new tensor each call."""
        q = _batched(batch[STATE_KEY])
        tactile = _batched(batch[TACTILE_KEY])
        cfg = self.config
        d = self.__dict__
        last: Tensor | None = d["_y"]
        nt, n = self.n_tactile, self.n_joints
        given = batch.get(ACTION_KEY)
        if given is not None:
            given = _batched(given)
        plan = self._plan() if self.folded_tick else None
        if (
            plan is not None
            and self.fast_tick
            and plan.cpu_float32
            and q.device.type == "cpu"
            and d["_hc"] is None  # an episode begun on another path stays on it
        ):
            fast = self._fast(plan, q.shape[0])
            if d["_fresh"]:
                fast.zero_state()
                d["_fresh"] = False
            y = fast.step(q, tactile, given, last, cfg.inference_mix)
            d["_y"] = y
            return y
        if not d["_fresh"]:
            raise ValueError("tasa_motion: this episode ran on the fast tick; call reset() before changing paths")
        selftouch = plan.selftouch if plan is not None else self.selftouch_of
        in_force = given if given is not None else None if last is None else last[:, nt + n :]
        if in_force is None:
            in_force = q  # first tick without a recorded command: the hand is taken to be at its target
        if last is not None and cfg.inference_mix < 1.0:
            a = cfg.inference_mix
            q = torch.lerp(last[:, nt : nt + n], q, a)
            tactile = torch.lerp(last[:, :nt], tactile, a)
        s_in = None
        if cfg.uses_selftouch:
            s_in = d["_s_next"] if d["_s_next"] is not None else selftouch(q, in_force)
        hc = d["_hc"]
        if hc is None:
            zeros = q.new_zeros(q.shape[0], cfg.hidden_dim)
            hc = (zeros, zeros)
        x = self.build_input(q, tactile, s_in)
        if plan is not None:
            h, c = torch.lstm_cell(x, hc, *plan.lstm)
            y = plan.decode(h)
        else:
            h, c = self.cell(x, hc)
            y = self.decoder(h)
        d["_hc"] = (h, c)
        if cfg.uses_selftouch:
            # c_hat is sent now, so it is the command in force at t+1, paired with q_hat_{t+1} (as in training).
            _, q_hat, c_hat = self.split(y)
            d["_s_next"] = selftouch(q_hat, c_hat) if cfg.selftouch_source == "predicted" else None
        d["_y"] = y
        return y

    def _as_dict(self, y: Tensor) -> dict[str, Tensor]:
        t_hat, q_hat, c_hat = self.split(y)
        return {"action": c_hat, "tactile": t_hat, "state": q_hat}

    @torch.no_grad()
    def predict_step(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """One 10 Hz tick: normalised q_t, T_t (and optionally `action`, the command in force at t, i.e. the one
        sent at t-1; by default the policy's own last command) -> next-step predictions.

        Returns normalised `action` (q_hat_cmd_{t+1}, the command to send), `tactile` (T_hat_{t+1}) and
        `state` (q_hat_{t+1}); the recurrent state carries over to the next call until `reset()`.
        """
        return self._as_dict(self._tick(batch))

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The next commanded joints (normalised; the postprocessor turns them into rad)."""
        return self._tick(batch)[:, self.n_tactile + self.n_joints :]

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.select_action(batch).unsqueeze(1)

    def last_prediction_physical(self) -> dict[str, Tensor] | None:
        """The last tick's predictions in rad and tactile counts (None before the first call)."""
        y = self.__dict__["_y"]
        if y is None:
            return None
        last = self._as_dict(y)
        return {
            "action": self.action_scaler.unnormalize(last["action"]),
            "tactile": self.tactile_scaler.unnormalize(last["tactile"]),
            "state": self.state_scaler.unnormalize(last["state"]),
        }

    def get_optim_params(self) -> list:
        return [p for p in self.parameters() if p.requires_grad]
