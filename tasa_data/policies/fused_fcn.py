"""A hand-fused training step for the self-touch FCN: forward, backward and Adam on one flat parameter buffer.

Autograd and torch.optim spend most of a step on bookkeeping when the model is 30k parameters and the batch
is 100. Here the parameters, Adam moments and gradients are each one contiguous vector, the backward pass is
written out (native GELU backward, dropout masks, weight and bias gradients written into the flat gradient),
Adam is one fused kernel over the whole vector, and `steps_per_call` steps run in one call: eagerly, as one
CUDA graph on a GPU (`use_cuda_graph`), or through torch.compile. The arithmetic equals torch.optim.Adam on
the same model (tests check it).
"""

from __future__ import annotations

import atexit
import logging
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from typing import Protocol

import torch
from torch import Tensor, nn

log = logging.getLogger(__name__)

_SQRT_HALF = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


class _FCNLike(Protocol):
    def linears(self) -> list[nn.Linear]: ...
    def dropout_after(self) -> list[bool]: ...


class TableIFCN(nn.Module):
    """The layers of `SelftouchFCN`, its base class (same module tree, state_dict keys, initialisation order), built
    without importing lerobot, so `tasa-train selftouch` reaches its first step before lerobot is loaded.

    Built after the same `torch.manual_seed` it draws the same initial weights as `TasaSelftouchPolicy` (tested);
    the trained weights go into the policy's FCN with `FusedFCNTrainer.write_to`, which checks the layer shapes.
    """

    def __init__(
        self, input_dim: int, output_dim: int, encoder_dims: Sequence[int], decoder_dims: Sequence[int], dropout: float
    ) -> None:
        super().__init__()
        widths = [input_dim, *encoder_dims, *decoder_dims, output_dim]
        layers: list[nn.Module] = []
        for k in range(len(widths) - 1):
            layers += [nn.Linear(widths[k], widths[k + 1]), nn.GELU()]
            if k < len(encoder_dims):
                layers.append(nn.Dropout(dropout))
        self.net = nn.Sequential(*layers)

    def linears(self) -> list[nn.Linear]:
        return [m for m in self.net if isinstance(m, nn.Linear)]

    def dropout_after(self) -> list[bool]:
        mods = list(self.net)
        linear_at = [i for i, m in enumerate(mods) if isinstance(m, nn.Linear)]
        return [i + 2 < len(mods) and isinstance(mods[i + 2], nn.Dropout) for i in linear_at]

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


# `--compile=auto` compiles phase 1 on CPU from this many samples left to train. The build takes about 90 s on a
# quiet 2-core CPU and the compiled step saves 5-8 us per sample (bench_train, quiet: 139k against 83k and 85k
# against 51k samples/s): 50 million samples save 250-400 s, three to four times the build. The paper's schedule
# (1.6e9) saves hours; the demo and the reproduce sizes (at most 7.2 million) stay eager.
AUTO_COMPILE_MIN_SAMPLES = 50_000_000


def has_cpp_compiler() -> bool:
    """Whether inductor's CPU backend can build here (CXX, g++ or c++ on PATH)."""
    return any(shutil.which(c) for c in (os.environ.get("CXX", ""), "g++", "c++") if c)


class FusedFCNTrainer:
    """Flat-buffer Adam training of a `SelftouchFCN` on pre-normalised tensors (X inputs, Y targets in [0, 1])."""

    def __init__(
        self,
        fcn: _FCNLike,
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
        self.grad = torch.zeros_like(self.flat)
        self.exp_avg = torch.zeros_like(self.flat)
        self.exp_avg_sq = torch.zeros_like(self.flat)
        self.step_count = torch.zeros((), device=self.device)
        self._params = self._views(self.flat)
        self._grads = self._views(self.grad)
        self._has_mask = [d and self.dropout > 0 for d in self.dropout_flags]
        # Loss = sum over outputs of column_weight * squared error, averaged over the batch.
        self.colw = column_weights.to(self.device, torch.float32)
        self.lr, self.betas, self.eps = float(lr), betas, float(eps)
        self._compiled: Callable | None = None
        self._graph: _StepGraph | None = None
        self._fused_adam = True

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

    def _check_layers(self, fcn: _FCNLike) -> None:
        shapes = [(lin.out_features, lin.in_features) for lin in fcn.linears()]
        if shapes != self.shapes or fcn.dropout_after() != self.dropout_flags:
            raise ValueError(
                f"FCN layers {shapes} (dropout after {fcn.dropout_after()}) differ from the trainer's {self.shapes} "
                f"({self.dropout_flags})"
            )

    def load_from(self, fcn: _FCNLike) -> None:
        self._check_layers(fcn)
        with torch.no_grad():
            for (w, b), lin in zip(self._views(self.flat), fcn.linears()):
                w.copy_(lin.weight)
                b.copy_(lin.bias)

    def write_to(self, fcn: _FCNLike) -> None:
        self._check_layers(fcn)
        with torch.no_grad():
            for (w, b), lin in zip(self._views(self.flat), fcn.linears()):
                lin.weight.copy_(w)
                lin.bias.copy_(b)

    # ----- the step -----
    def _one_step(self, x: Tensor, y: Tensor, masks: list[Tensor], colw2: Tensor) -> Tensor:
        """One step in place: forward, written-out backward into the flat gradient, Adam; returns 2 x loss.

        About 30 tensor ops (autograd + torch.optim.Adam on the same module: about 200): native GELU and
        its backward, gradients written straight into their slices of `grad`, one fused Adam kernel over
        the whole flat vector.
        """
        params, grads = self._params, self._grads
        inputs, pres = [], []
        used: list[Tensor | None] = []
        h = x
        k_mask = 0
        for k, (w, b) in enumerate(params):
            inputs.append(h)
            z = torch.addmm(b, h, w.t())
            pres.append(z)
            h = torch.nn.functional.gelu(z)
            if self._has_mask[k]:
                mk = masks[k_mask]
                k_mask += 1
                h = h * mk
                used.append(mk)
            else:
                used.append(None)
        diff = h - y
        g = diff * colw2  # d loss / d output, loss = sum(colw * diff^2) / batch
        loss2 = torch.vdot(diff.view(-1), g.view(-1))  # = 2 x loss
        for k in range(len(params) - 1, -1, -1):
            used_k = used[k]
            if used_k is not None:
                g = g * used_k
            g_z = torch.ops.aten.gelu_backward(g, pres[k])
            gw, gb = grads[k]
            torch.sum(g_z, 0, out=gb)
            torch.mm(g_z.t(), inputs[k], out=gw)
            if k > 0:
                g = torch.mm(g_z, params[k][0])
        self.step_count.add_(1)
        b1, b2 = self.betas
        if self._fused_adam:
            torch._fused_adam_(
                [self.flat], [self.grad], [self.exp_avg], [self.exp_avg_sq], [], [self.step_count],
                lr=self.lr, beta1=b1, beta2=b2, weight_decay=0.0, eps=self.eps, amsgrad=False, maximize=False,
            )  # fmt: skip
        else:  # the same arithmetic in plain ops (what torch.compile traces)
            g = self.grad
            self.exp_avg.mul_(b1).add_(g, alpha=1 - b1)
            self.exp_avg_sq.mul_(b2).addcmul_(g, g, value=1 - b2)
            bc1 = 1 - b1**self.step_count
            bc2 = (1 - b2**self.step_count).sqrt()
            denom = (self.exp_avg_sq.sqrt() / bc2).add_(self.eps)
            self.flat.sub_(self.exp_avg / denom * (self.lr / bc1))
        return loss2

    def _steps(self, xb: Tensor, yb: Tensor, rand: list[Tensor], losses: Tensor) -> None:
        """Steps over (steps, batch, ...) inputs and dropout draws, in place; each step's loss into `losses`."""
        # One pass per mask: keep_scale where the draw survives, 0 where it drops (the same values as
        # (r >= p) * keep_scale).
        masks = [torch.where(r >= self.dropout, self.keep_scale, 0.0) for r in rand]
        colw2 = self.colw * (2.0 / xb.shape[1])
        out = [self._one_step(xb[s], yb[s], [m[s] for m in masks], colw2) for s in range(xb.shape[0])]
        torch.stack(out, out=losses)
        losses.mul_(0.5)

    def compile(self) -> None:
        """Compile the multi-step function with inductor (one graph per steps-per-call shape, built at the first call:
        about a minute for 8 steps on a loaded two-core CPU, longer for more; `run` falls back to eager if it fails).

        Kernels go to a cache private to this process unless TORCHINDUCTOR_CACHE_DIR is set (`private_inductor_cache`).
        On CPU the graph's wrapper is C++ too (inductor's cpp_wrapper): the steps' many small kernel calls then skip
        Python (measured 3.2x the plain loop against 2.8x with the Python wrapper, and a shorter build).
        """
        if self.device.type == "cpu" and not has_cpp_compiler():
            raise RuntimeError("--compile=true on CPU needs a C++ compiler (g++ or c++ on PATH, or CXX): none found")
        private_inductor_cache()
        self._fused_adam = False
        if self.device.type == "cpu":
            self._compiled = torch.compile(self._steps, dynamic=False, options={"cpp_wrapper": True})
        else:
            self._compiled = torch.compile(self._steps, dynamic=False)

    def run(self, X: Tensor, Y: Tensor, idx: Tensor, generator: torch.Generator) -> Tensor:
        """Train on batches idx (steps, batch) of rows of X/Y; returns each step's loss.

        With a captured CUDA graph of this shape (`use_cuda_graph`) the rows and dropout draws go into its
        static buffers and the whole multi-step call is one graph replay; otherwise eager (or compiled).
        """
        n_steps, batch = idx.shape
        graph = self._graph if self._graph is not None and self._graph.shape == (n_steps, batch) else None
        if graph is not None:
            torch.index_select(X, 0, idx.reshape(-1), out=graph.xb.view(-1, X.shape[1]))
            torch.index_select(Y, 0, idx.reshape(-1), out=graph.yb.view(-1, Y.shape[1]))
            for r in graph.rand:
                torch.rand(r.shape, generator=generator, device=self.device, out=r)
            graph.graph.replay()
            return graph.losses.clone()
        rand = [
            torch.rand(n_steps, batch, w, device=self.device, generator=generator) for w in self.widths_with_dropout
        ]
        losses = torch.empty(n_steps, device=self.device)
        rows = idx.reshape(-1)  # index_select of flat rows: about 3x faster than advanced indexing with (steps, batch)
        xb = torch.index_select(X, 0, rows).view(n_steps, batch, X.shape[1])
        yb = torch.index_select(Y, 0, rows).view(n_steps, batch, Y.shape[1])
        if self._compiled is None:
            self._steps(xb, yb, rand, losses)
            return losses
        saved = [t.clone() for t in self.state_tensors()]
        try:
            self._compiled(xb, yb, rand, losses)
        except Exception as e:  # inductor could not build or load its kernels: the same steps, eagerly
            log.warning("torch.compile of the training step failed (%s: %s); training eagerly", type(e).__name__, e)
            self._compiled, self._fused_adam = None, True
            for t, v in zip(self.state_tensors(), saved):
                t.copy_(v)
            self._steps(xb, yb, rand, losses)
        return losses

    def state_tensors(self) -> list[Tensor]:
        """What a step changes: parameters, Adam moments, the step count (and the gradient buffer)."""
        return [self.flat, self.exp_avg, self.exp_avg_sq, self.step_count, self.grad]

    def use_cuda_graph(self, n_steps: int, batch: int) -> bool:
        """Capture `n_steps` steps of `batch` rows as one CUDA graph (replayed by `run`); False off CUDA."""
        if self.device.type != "cuda":
            return False
        self._graph = _StepGraph(self, n_steps, batch)
        return True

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


_PRIVATE_CACHE: str | None = None


def _inductor_default_cache() -> str:
    """The shared folder inductor uses when TORCHINDUCTOR_CACHE_DIR is unset (/tmp/torchinductor_<user>)."""
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    return default_cache_dir()


def private_inductor_cache() -> str:
    """Point inductor's kernel cache at a folder of this process's own (removed at exit), unless the user set
    TORCHINDUCTOR_CACHE_DIR; returns the folder in use.

    The shared default (/tmp/torchinductor_<user>) is written by every concurrent compile on the machine, and a
    kernel library read while another process rewrites it fails to load ("file too short"). A private folder
    costs a fresh compile per process; set TORCHINDUCTOR_CACHE_DIR to reuse kernels across runs.
    """
    global _PRIVATE_CACHE
    chosen = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    # Inductor writes its shared default into the variable the first time anything asks it for a folder: that
    # value is no one's choice, and is replaced like an unset one.
    if chosen and chosen != _inductor_default_cache():
        return chosen
    if _PRIVATE_CACHE is None:
        _PRIVATE_CACHE = tempfile.mkdtemp(prefix="tasa-inductor-")
        atexit.register(shutil.rmtree, _PRIVATE_CACHE, True)
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = _PRIVATE_CACHE
    return _PRIVATE_CACHE


class _StepGraph:
    """`steps` fused steps captured as one CUDA graph over static input buffers (torch.cuda.graphs).

    Capture records kernels without running them; the warm-up call before it does run, so the training
    state is saved before and restored after (the graph then starts from the untouched model).
    """

    def __init__(self, trainer: FusedFCNTrainer, steps: int, batch: int) -> None:
        dev = trainer.device
        self.shape = (steps, batch)
        self.xb = torch.zeros(steps, batch, trainer.shapes[0][1], device=dev)
        self.yb = torch.zeros(steps, batch, trainer.shapes[-1][0], device=dev)
        self.rand = [torch.ones(steps, batch, w, device=dev) for w in trainer.widths_with_dropout]
        self.losses = torch.zeros(steps, device=dev)
        saved = [t.clone() for t in trainer.state_tensors()]
        side = torch.cuda.Stream(dev)
        side.wait_stream(torch.cuda.current_stream(dev))
        with torch.cuda.stream(side):
            trainer._steps(self.xb, self.yb, self.rand, self.losses)
        torch.cuda.current_stream(dev).wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            trainer._steps(self.xb, self.yb, self.rand, self.losses)
        for t, v in zip(trainer.state_tensors(), saved):
            t.copy_(v)
