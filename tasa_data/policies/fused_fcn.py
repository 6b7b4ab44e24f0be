"""A hand-fused training step for the self-touch FCN: forward, backward and Adam on one flat parameter buffer.

Autograd and torch.optim spend most of a step on bookkeeping when the model is 30k parameters and the batch
is 100. Here the parameters, Adam moments and gradients are each one contiguous vector, the backward pass is
written out (GELU derivative, dropout masks, weight and bias gradients), and `steps_per_call` steps run in
one function, which torch.compile turns into a single graph. The arithmetic equals torch.optim.Adam on the
same model (tests check it).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from tasa_data.policies.modeling_tasa_selftouch import SelftouchFCN

_SQRT_HALF = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


class FusedFCNTrainer:
    """Flat-buffer Adam training of a `SelftouchFCN` on pre-normalised tensors (X inputs, Y targets in [0, 1])."""

    def __init__(
        self,
        fcn: SelftouchFCN,
        column_weights: Tensor,
        dropout: float,
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        device: torch.device | str = "cpu",
    ) -> None:
        self.device = torch.device(device)
        linears = fcn.linears()
        self.shapes = [(lin.out_features, lin.in_features) for lin in linears]
        self.dropout_flags = fcn.dropout_after()
        self.dropout = float(dropout)
        self.keep_scale = 1.0 / (1.0 - self.dropout) if self.dropout > 0 else 1.0
        self.widths_with_dropout = [o for (o, _), d in zip(self.shapes, self.dropout_flags) if d and self.dropout > 0]
        self.numel = sum(o * i + o for o, i in self.shapes)
        self.flat = torch.zeros(self.numel, device=self.device)
        self.load_from(fcn)
        self.exp_avg = torch.zeros_like(self.flat)
        self.exp_avg_sq = torch.zeros_like(self.flat)
        self.step_count = torch.zeros((), device=self.device)
        # Loss = sum over outputs of column_weight * squared error, averaged over the batch.
        self.colw = column_weights.to(self.device, torch.float32)
        self.lr, self.betas, self.eps = float(lr), betas, float(eps)
        self._compiled: Callable | None = None

    # ----- parameters in and out of the module -----
    def _views(self, flat: Tensor) -> list[tuple[Tensor, Tensor]]:
        out, off = [], 0
        for o, i in self.shapes:
            w = flat[off : off + o * i].view(o, i)
            off += o * i
            b = flat[off : off + o]
            off += o
            out.append((w, b))
        return out

    def load_from(self, fcn: SelftouchFCN) -> None:
        with torch.no_grad():
            for (w, b), lin in zip(self._views(self.flat), fcn.linears()):
                w.copy_(lin.weight)
                b.copy_(lin.bias)

    def write_to(self, fcn: SelftouchFCN) -> None:
        with torch.no_grad():
            for (w, b), lin in zip(self._views(self.flat), fcn.linears()):
                lin.weight.copy_(w)
                lin.bias.copy_(b)

    # ----- the step -----
    def _one_step(
        self, flat: Tensor, m: Tensor, v: Tensor, t: Tensor, x: Tensor, y: Tensor, masks: list[Tensor]
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        params = self._views(flat)
        acts, pres = [x], []
        used_masks: list[Tensor | None] = []  # per layer: its dropout mask, None without dropout
        h = x
        k_mask = 0
        for k, (w, b) in enumerate(params):
            z = torch.addmm(b, h, w.t())
            cdf = 0.5 * (1.0 + torch.erf(z * _SQRT_HALF))
            h = z * cdf
            pres.append((z, cdf))
            if self.dropout_flags[k] and self.dropout > 0:
                mk = masks[k_mask]
                k_mask += 1
                h = h * mk
                used_masks.append(mk)
            else:
                used_masks.append(None)
            acts.append(h)
        diff = h - y
        batch = x.shape[0]
        loss = (diff * diff * self.colw).sum() / batch
        g_out = diff * (self.colw * (2.0 / batch))
        grads: list[Tensor] = []
        for k in range(len(params) - 1, -1, -1):
            used = used_masks[k]
            if used is not None:
                g_out = g_out * used
            z, cdf = pres[k]
            # d/dz [z * Phi(z)] = Phi(z) + z * phi(z)
            g_z = g_out * (cdf + z * torch.exp(-0.5 * z * z) * _INV_SQRT_2PI)
            grads.append(g_z.sum(0))
            grads.append((g_z.t() @ acts[k]).reshape(-1))
            if k > 0:
                g_out = g_z @ params[k][0]
        g = torch.cat(grads[::-1])
        b1, b2 = self.betas
        t = t + 1
        m = m * b1 + g * (1 - b1)
        v = v * b2 + g * g * (1 - b2)
        bc1 = 1 - b1**t
        bc2 = 1 - b2**t
        flat = flat - (self.lr / bc1) * m / (v.sqrt() / bc2.sqrt() + self.eps)
        return flat, m, v, t, loss

    def _steps(
        self, flat: Tensor, m: Tensor, v: Tensor, t: Tensor, X: Tensor, Y: Tensor, idx: Tensor, rand: list[Tensor]
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        losses = []
        for s in range(idx.shape[0]):
            rows = idx[s]
            masks = [(r[s] >= self.dropout).to(X.dtype) * self.keep_scale for r in rand]
            flat, m, v, t, loss = self._one_step(flat, m, v, t, X[rows], Y[rows], masks)
            losses.append(loss)
        return flat, m, v, t, torch.stack(losses)

    def compile(self) -> None:
        """Compile the multi-step function (one graph per steps-per-call shape; a few seconds to a minute once)."""
        self._compiled = torch.compile(self._steps, dynamic=False, fullgraph=True)

    def run(self, X: Tensor, Y: Tensor, idx: Tensor, generator: torch.Generator) -> Tensor:
        """Train on batches idx (steps, batch) of rows of X/Y; returns each step's loss."""
        n_steps, batch = idx.shape
        rand = [
            torch.rand(n_steps, batch, w, device=self.device, generator=generator) for w in self.widths_with_dropout
        ]
        fn = self._compiled if self._compiled is not None else self._steps
        self.flat, self.exp_avg, self.exp_avg_sq, self.step_count, losses = fn(
            self.flat, self.exp_avg, self.exp_avg_sq, self.step_count, X, Y, idx, rand
        )
        return losses

    @torch.no_grad()
    def evaluate(self, X: Tensor, Y: Tensor, chunk: int = 65536) -> tuple[float, Tensor]:
        """(weighted loss, per-column MSE) without dropout over all rows."""
        total = torch.zeros((), device=self.device)
        per_col = torch.zeros(Y.shape[1], device=self.device)
        params = self._views(self.flat)
        for s in range(0, X.shape[0], chunk):
            h = X[s : s + chunk]
            for w, b in params:
                h = torch.nn.functional.gelu(torch.addmm(b, h, w.t()))
            d2 = (h - Y[s : s + chunk]) ** 2
            per_col += d2.sum(0)
            total += (d2 * self.colw).sum()
        n = max(X.shape[0], 1)
        return float(total / n), per_col / n
