"""The tasa-train loops: the self-touch FCN on the fused step, the motion LSTM on whole episodes.

Both read the dataset once (`load_episodes`), normalise it once with the training split's min/max, keep it
as tensors on the training device, shuffle by index with a seeded generator (no DataLoader), validate on
the test split, checkpoint in lerobot's pretrained format, resume, and write metrics.json and a curve.
"""

from __future__ import annotations

import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from tasa_data.datasets.loading import EpisodeArrays, load_episodes
from tasa_data.hand import HandProfile
from tasa_data.policies import checkpoints
from tasa_data.policies.convergence import loss_trend, trend_message
from tasa_data.policies.scaling import minmax_stats

if TYPE_CHECKING:
    from lerobot.policies.pretrained import PreTrainedPolicy

    from tasa_data.policies.configuration_tasa_selftouch import TasaSelftouchConfig

log = logging.getLogger(__name__)

STATE, TACTILE, ACTION = "observation.state", "observation.tactile", "action"


class TrainingError(ValueError):
    """A training run cannot start or continue; the message says what to change."""


# TasaSelftouchConfig's choices and Table I widths, repeated here so that phase 1 reaches its first step without
# importing lerobot (tests check they agree with the config class).
SELFTOUCH_PAIRINGS = ("prev", "same")
SELFTOUCH_AUX_TARGETS = ("state", "command", "none")
SELFTOUCH_ENCODER_DIMS = (64, 128)
SELFTOUCH_DECODER_DIMS = (64,)


@dataclass
class SelftouchSettings:
    """What phase 1 needs before its first step, without lerobot: the fields of `TasaSelftouchConfig` that
    tasa-train sets. `build()` makes the real config (importing lerobot) when the first checkpoint is written;
    `train_selftouch` takes either this or a `TasaSelftouchConfig`.
    """

    profile: HandProfile
    pairing: str = "prev"
    aux_target: str = "state"
    aux_loss_weight: float = 1.0
    tactile_loss_weight: float = 1.0
    dropout: float = 0.2
    optimizer_lr: float = 1e-3
    encoder_dims: tuple[int, ...] = SELFTOUCH_ENCODER_DIMS
    decoder_dims: tuple[int, ...] = SELFTOUCH_DECODER_DIMS

    def __post_init__(self) -> None:
        # The same checks as TasaSelftouchConfig.__post_init__, so a bad flag fails before training, not after.
        if self.pairing not in SELFTOUCH_PAIRINGS:
            raise TrainingError(f"tasa_selftouch: pairing {self.pairing!r} must be one of {SELFTOUCH_PAIRINGS}")
        if self.aux_target not in SELFTOUCH_AUX_TARGETS:
            raise TrainingError(
                f"tasa_selftouch: aux_target {self.aux_target!r} must be one of {SELFTOUCH_AUX_TARGETS}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise TrainingError(f"tasa_selftouch: dropout {self.dropout} must be in [0, 1)")

    @property
    def input_dim(self) -> int:
        return self.profile.selftouch_input_dim

    @property
    def output_dim(self) -> int:
        return self.profile.selftouch_output_dim

    def build(self) -> TasaSelftouchConfig:
        from tasa_data.policies.configuration_tasa_selftouch import TasaSelftouchConfig

        config = TasaSelftouchConfig(
            device="cpu",
            pairing=self.pairing,
            aux_target=self.aux_target,
            aux_loss_weight=self.aux_loss_weight,
            tactile_loss_weight=self.tactile_loss_weight,
            dropout=self.dropout,
            optimizer_lr=self.optimizer_lr,
            encoder_dims=list(self.encoder_dims),
            decoder_dims=list(self.decoder_dims),
            push_to_hub=False,
        )
        config.set_profile(self.profile)
        return config


@dataclass
class RunOptions:
    """What every tasa-train run shares (the CLI fills it)."""

    dataset_root: Path
    output_dir: Path
    epochs: int
    batch_size: int
    lr: float
    seed: int = 0
    device: str = "auto"
    # torch.compile phase 1's step: True, False, or None ("auto": on CPU for long runs, `use_compile`).
    compile: bool | None = None
    eval_every: int = 0  # epochs; 0 = only at the end
    save_every: int = 0  # epochs; 0 = only at the end
    resume: bool = False
    progress: bool = True
    threads: int = 0
    steps_per_call: int = 25
    # On CUDA: capture each phase's whole training step (phase 1: steps_per_call fused steps) as one CUDA
    # graph and replay it (torch.cuda.graphs); False, or off CUDA, runs the same step eagerly.
    cuda_graph: bool = True
    train_split: str | None = "train"
    val_split: str | None = "test"
    exclude_outcomes: tuple[str, ...] = ()  # sidecar outcomes left out of training and validation
    extra: dict[str, Any] = field(default_factory=dict)


def use_compile(choice: bool | None, device: torch.device, samples_left: int) -> bool:
    """Whether to compile phase 1's step: `choice` when given; "auto" (None) on CPU from AUTO_COMPILE_MIN_SAMPLES
    samples left to train, where a C++ compiler is found (the build then pays for itself several times over)."""
    from tasa_data.policies.fused_fcn import AUTO_COMPILE_MIN_SAMPLES, has_cpp_compiler

    if choice is not None:
        return choice
    if device.type != "cpu" or samples_left < AUTO_COMPILE_MIN_SAMPLES:
        return False
    if not has_cpp_compiler():
        log.info("--compile=auto: no C++ compiler (g++, c++ or CXX) found: training eagerly, about 1.7x slower")
        return False
    log.info(
        "--compile=auto: %.0f million samples to train, compiling the step first (about 1.5 min on 2 cores; "
        "--compile=false skips it)",
        samples_left / 1e6,
    )
    return True


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise TrainingError(f"--device={name} but no CUDA GPU is visible: use --device=cpu or --device=auto")
    if name not in ("cpu",) and not name.startswith("cuda"):
        raise TrainingError(f"--device={name!r}: expected cpu, cuda, cuda:N or auto")
    return torch.device(name)


def prepare_output(opts: RunOptions) -> Path | None:
    """The checkpoint to resume from (None for a fresh run); refuses to overwrite a previous run."""
    out = opts.output_dir
    if opts.resume:
        ckpt = checkpoints.last_checkpoint(out)
        if ckpt is None:
            raise TrainingError(f"--resume=true but {out}/checkpoints/last does not exist: nothing to resume")
        return ckpt
    if out.exists() and any(out.iterdir()):
        raise TrainingError(f"output folder {out} exists and is not empty: pass --resume=true or another --output_dir")
    out.mkdir(parents=True, exist_ok=True)
    return None


def load_splits(opts: RunOptions) -> tuple[EpisodeArrays, EpisodeArrays | None, float]:
    t0 = time.perf_counter()
    keep = None
    if opts.exclude_outcomes:
        from tasa_data.datasets import sidecar

        records = sidecar.read_episodes(opts.dataset_root)
        if records:
            keep = [r.episode_index for r in records if r.outcome not in opts.exclude_outcomes]
            left_out = len(records) - len(keep)
            if left_out:
                log.info("leaving out %d episodes with outcome %s", left_out, "/".join(opts.exclude_outcomes))
    train = load_episodes(opts.dataset_root, split=opts.train_split, episodes=keep)
    if train.num_frames == 0:
        raise TrainingError(f"{opts.dataset_root} has no {opts.train_split!r} episodes to train on")
    val = None
    if opts.val_split:
        try:
            val = load_episodes(opts.dataset_root, split=opts.val_split, episodes=keep)
        except ValueError:
            val = None
        if val is not None and val.num_frames == 0:
            val = None
    return train, val, time.perf_counter() - t0


def start_run(opts: RunOptions) -> tuple[torch.device, Path | None, EpisodeArrays, EpisodeArrays | None, float]:
    """Device, threads, the output folder (and the checkpoint to resume from), the splits and their load time."""
    device = resolve_device(opts.device)
    if opts.threads > 0:
        torch.set_num_threads(opts.threads)
    resume_from = prepare_output(opts)
    train, val, load_s = load_splits(opts)
    log.info(
        "loaded %d train / %d test episodes (%d / %d frames) in %.2f s",
        train.num_episodes,
        0 if val is None else val.num_episodes,
        train.num_frames,
        0 if val is None else val.num_frames,
        load_s,
    )
    return device, resume_from, train, val, load_s


def build_or_resume(
    policy_cls: type[PreTrainedPolicy],
    config: Any,
    train: EpisodeArrays,
    resume_from: Path | None,
    seed: int,
    device: torch.device,
) -> tuple[Any, Any, dict]:
    """A new policy scaled from the train split, or the one saved in `resume_from`; on `device`."""
    if resume_from is not None:
        folder = resume_from / checkpoints.PRETRAINED_DIR
        policy = policy_cls.from_pretrained(folder, config=checkpoints.load_config(folder))
        config = policy.config
        stats = {k: {"min": s.min.numpy(), "max": s.max.numpy()} for k, s in _scalers(policy).items()}
    else:
        config.device = device.type
        config.input_features, config.output_features = policy_features(train)
        stats = dataset_stats(train)
        torch.manual_seed(seed)
        policy = policy_cls(config, dataset_stats=stats)
    config.device = device.type
    policy.to(device)
    return policy, config, stats


def dataset_stats(arrays: EpisodeArrays) -> dict[str, dict[str, np.ndarray]]:
    """min/max (and mean/std) per feature of the training split: what the processors and buffers use."""
    return {
        STATE: minmax_stats(arrays.state),
        TACTILE: minmax_stats(arrays.tactile),
        ACTION: minmax_stats(arrays.action),
    }


def policy_features(arrays: EpisodeArrays) -> tuple[dict, dict]:
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {
        STATE: PolicyFeature(type=FeatureType.STATE, shape=(arrays.n_joints,)),
        TACTILE: PolicyFeature(type=FeatureType.STATE, shape=(arrays.n_tactile,)),
    }
    outputs = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(arrays.n_joints,))}
    return inputs, outputs


def paired_commands(arrays: EpisodeArrays, pairing: str) -> np.ndarray:
    """The command paired with every q_t (docs/training.md, "Command pairing").

    "prev": action[t], the target the PD loop was tracking when q_t was read (the paper's q^des_{t-1});
    "same": action[t+1], the command emitted at tick t; an episode's last frame pairs with its own action[t].
    """
    if pairing == "prev":
        return arrays.action
    if pairing != "same":
        raise TrainingError(f"pairing {pairing!r} must be prev or same")
    nxt = np.empty_like(arrays.action)
    nxt[:-1] = arrays.action[1:]
    last = (arrays.starts + arrays.lengths - 1)[arrays.lengths > 0]
    nxt[last] = arrays.action[last]
    return nxt


def _normalize(x: np.ndarray, stats: dict[str, np.ndarray]) -> np.ndarray:
    span = stats["max"] - stats["min"]
    span = np.where(span == 0, 1e-8, span)
    return (2 * (x - stats["min"]) / span - 1).astype(np.float32)


class Progress:
    """tqdm over steps with loss and samples/s, or periodic log lines when disabled."""

    def __init__(self, total: int, initial: int, enabled: bool, desc: str) -> None:
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=desc, unit="step", dynamic_ncols=True, smoothing=0.1)

    def update(self, n: int, loss: float, rate: float) -> None:
        if self.bar is not None:
            self.bar.update(n)
            self.bar.set_postfix(loss=f"{loss:.4g}", samples_s=f"{rate:,.0f}", refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# =====================================================================================================
# Phase 1: self-touch FCN
# =====================================================================================================


def selftouch_tensors(
    arrays: EpisodeArrays, stats: dict, pairing: str, aux_target: str, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """X = [q_t, command] normalised to [-1, 1]; Y = [T_t, aux] in [0, 1] (the final GELU's range)."""
    q = _normalize(arrays.state, stats[STATE])
    cmd = _normalize(paired_commands(arrays, pairing), stats[ACTION])
    tac = _normalize(arrays.tactile, stats[TACTILE])
    aux = cmd if aux_target == "command" else q
    X = np.concatenate([q, cmd], axis=1)
    Y = np.concatenate([(tac + 1) / 2, (aux + 1) / 2], axis=1)
    return torch.from_numpy(X).to(device), torch.from_numpy(Y).to(device)


def check_profile(arrays: EpisodeArrays, profile: HandProfile, policy: str) -> None:
    """The dataset's joint and tactile widths must match the hand profile (checked before training starts)."""
    if (arrays.n_joints, arrays.n_tactile) != (profile.n_joints, profile.n_tactile):
        raise TrainingError(
            f"{policy}: the dataset has {arrays.n_joints} joints / {arrays.n_tactile} tactile values but the hand "
            f"profile (active_fingers={list(profile.active_fingers)}, taxel_rows={list(profile.taxel_rows)}) gives "
            f"{profile.n_joints} / {profile.n_tactile}: pass --hand matching the dataset"
        )


def train_selftouch(opts: RunOptions, config: Any) -> dict[str, Any]:
    """Phase 1 with the fused step. `config` is a TasaSelftouchConfig or a SelftouchSettings (profile, sizes,
    pairing, weights).

    A fresh run trains from the first step without lerobot: the FCN's layers are built as `TableIFCN` (the
    same initial weights as the policy's, same seed), and the lerobot policy and processors are made when the
    first checkpoint is written (lerobot's import is most of a cold start). A resumed run loads its policy first.
    """
    from tasa_data.policies.fused_fcn import FusedFCNTrainer, TableIFCN

    device, resume_from, train, val, load_s = start_run(opts)
    p = config.profile
    check_profile(train, p, "tasa_selftouch")
    policy: Any = None
    pre: Any = None
    post: Any = None
    if resume_from is not None:
        policy_cls = _selftouch_policy_class()
        policy, config, stats = build_or_resume(policy_cls, config, train, resume_from, opts.seed, device)
        fcn: Any = policy.fcn
    else:
        stats = dataset_stats(train)
        torch.manual_seed(opts.seed)
        enc, dec = list(config.encoder_dims), list(config.decoder_dims or [])
        fcn = TableIFCN(config.input_dim, config.output_dim, enc, dec, config.dropout).to(device)

    def ensure_policy() -> Any:
        """The lerobot policy and processors (built once, at the first checkpoint of a fresh run)."""
        nonlocal policy, config, pre, post
        if policy is None:
            if isinstance(config, SelftouchSettings):
                config = config.build()
            with torch.random.fork_rng(devices=[]):  # its own random init is overwritten by the trained weights
                policy, config, _ = build_or_resume(_selftouch_policy_class(), config, train, None, opts.seed, device)
        if pre is None:
            from tasa_data.policies.processor_tasa_selftouch import make_tasa_selftouch_pre_post_processors

            pre, post = make_tasa_selftouch_pre_post_processors(config, dataset_stats=stats)
        return policy

    X, Y = selftouch_tensors(train, stats, config.pairing, config.aux_target, device)
    Xv = Yv = None
    if val is not None:
        Xv, Yv = selftouch_tensors(val, stats, config.pairing, config.aux_target, device)
    w_aux = 0.0 if config.aux_target == "none" else config.aux_loss_weight
    colw = torch.cat(
        [
            torch.full((p.n_tactile,), config.tactile_loss_weight / p.n_tactile),
            torch.full((p.n_joints,), w_aux / p.n_joints),
        ]
    )
    trainer = FusedFCNTrainer(fcn, colw, config.dropout, lr=opts.lr, device=device)

    gen = torch.Generator(device=device)
    gen.manual_seed(opts.seed)
    n = X.shape[0]
    B = opts.batch_size
    steps_per_epoch = n // B
    if steps_per_epoch == 0:
        raise TrainingError(f"{n} training frames is fewer than one batch of {B}: lower --batch_size")
    history: list[dict[str, Any]] = []
    epoch0 = 0
    if resume_from is not None:
        tensors, progress = checkpoints.load_training_state(resume_from)
        trainer.exp_avg.copy_(tensors["exp_avg"])
        trainer.exp_avg_sq.copy_(tensors["exp_avg_sq"])
        trainer.step_count.copy_(tensors["step_count"])
        gen.set_state(tensors["generator"])
        epoch0, history = int(progress["epoch"]), list(progress["history"])
        log.info("resumed from %s at epoch %d", resume_from, epoch0)
    # At most one epoch per call: a call longer than the epoch would only ever run its eager tail (below).
    K = max(1, min(opts.steps_per_call, steps_per_epoch))
    graphed = opts.cuda_graph and trainer.use_cuda_graph(K, B)
    if graphed:
        log.info("phase 1 step: %d fused steps of batch %d captured as one CUDA graph", K, B)
    compiling = not graphed and use_compile(opts.compile, device, (opts.epochs - epoch0) * steps_per_epoch * B)
    if compiling:
        try:
            trainer.compile()
        except RuntimeError as e:  # no C++ compiler: say so before training, not with an inductor traceback
            raise TrainingError(str(e)) from None

    mean_pred = None
    if Yv is not None:
        mean_pred = float((((Yv - Y.mean(0)) ** 2) * trainer.colw).sum(1).mean())

    def validate(epoch: int, record: dict[str, Any]) -> None:
        if Xv is None or Yv is None:
            return
        val_loss, per_col = trainer.evaluate(Xv, Yv)
        record.update(
            val_loss=val_loss, val_tactile_mse=float(per_col[: p.n_tactile].mean()), val_mean_predictor=mean_pred
        )

    def checkpoint(epoch: int) -> None:
        trainer.write_to(ensure_policy().fcn)
        checkpoints.save_checkpoint(
            opts.output_dir,
            epoch * steps_per_epoch,
            policy,
            pre,
            post,
            {
                "exp_avg": trainer.exp_avg,
                "exp_avg_sq": trainer.exp_avg_sq,
                "step_count": trainer.step_count,
                "generator": gen.get_state(),
            },
            {"epoch": epoch, "history": history, "policy": "tasa_selftouch"},
        )

    total_steps = opts.epochs * steps_per_epoch
    bar = Progress(total_steps, epoch0 * steps_per_epoch, opts.progress, "tasa-train selftouch")
    t_start = time.perf_counter()
    samples_done = 0
    compile_s: float | None = None
    first_step_at: float | None = None  # wall clock (time.time) when the first call returned
    first_step_cpu_s: float | None = None
    last_loss = math.nan
    try:
        for epoch in range(epoch0, opts.epochs):
            perm = torch.randperm(n, device=device, generator=gen)[: steps_per_epoch * B].view(steps_per_epoch, B)
            losses = []
            for s in range(0, steps_per_epoch, K):
                t0 = time.perf_counter()
                chunk = perm[s : s + K]
                if chunk.shape[0] < K and trainer._compiled is not None:
                    # A short tail would compile a second graph; run it eagerly instead.
                    fn, trainer._compiled = trainer._compiled, None
                    out = trainer.run(X, Y, chunk, gen)
                    trainer._compiled = fn
                else:
                    out = trainer.run(X, Y, chunk, gen)
                losses.append(out)
                if first_step_at is None:
                    first_step_at = time.time()
                    # This process's CPU seconds so far (imports, load, build, first call): what launch to first
                    # step takes on a quiet machine, whatever the load now.
                    first_step_cpu_s = time.process_time()
                if (graphed or compiling) and compile_s is None:
                    # The first compiled call compiles; keep it out of the throughput figure.
                    compile_s = time.perf_counter() - t0
                    t_start += compile_s
                else:
                    samples_done += chunk.numel()
                if opts.progress:
                    last_loss = float(out[-1])
                    bar.update(chunk.shape[0], last_loss, chunk.numel() / max(time.perf_counter() - t0, 1e-9))
            record: dict[str, Any] = {"epoch": epoch + 1, "train_loss": float(torch.cat(losses).mean())}
            last_loss = record["train_loss"]
            is_last = epoch + 1 == opts.epochs
            if is_last or (opts.eval_every and (epoch + 1) % opts.eval_every == 0):
                validate(epoch + 1, record)
            history.append(record)
            if not is_last and opts.save_every and (epoch + 1) % opts.save_every == 0:
                checkpoint(epoch + 1)
    finally:
        bar.close()
    wall = time.perf_counter() - t_start
    checkpoint(opts.epochs)
    final = opts.output_dir / checkpoints.PRETRAINED_DIR
    if final.exists():
        shutil.rmtree(final)
    checkpoints.save_pretrained(final, policy, pre, post)
    metrics = {
        "policy": "tasa_selftouch",
        "dataset": str(opts.dataset_root),
        "device": device.type,
        "compiled": trainer._compiled is not None,  # False after a failed compile (eager fallback)
        "steps_per_call": K,
        "cuda_graph": graphed,
        "compile_s": compile_s,
        "train_frames": n,
        "val_frames": 0 if Xv is None else int(Xv.shape[0]),
        "epochs": opts.epochs,
        "steps": opts.epochs * steps_per_epoch,
        "batch_size": B,
        "samples_this_run": samples_done,
        "wall_s_this_run": wall,
        "samples_per_s": samples_done / wall if wall > 0 else 0.0,
        "dataset_load_s": load_s,
        "first_step_at": first_step_at,
        "first_step_cpu_s": first_step_cpu_s,
        "final_train_loss": last_loss,
        "convergence": _convergence(history, opts.epochs),
        "history": history,
    }
    vals = [h for h in history if "val_loss" in h]
    if vals:
        metrics.update(
            final_val_loss=vals[-1]["val_loss"],
            final_val_tactile_mse=vals[-1]["val_tactile_mse"],
            val_mean_predictor=mean_pred,
        )
    checkpoints.write_metrics(opts.output_dir, metrics)
    checkpoints.plot_curve(opts.output_dir, history, "tasa_selftouch")
    return metrics


def _convergence(history: list[dict[str, Any]], epochs: int) -> dict[str, Any]:
    trend = loss_trend(history)
    msg = trend_message(trend, epochs)
    if msg:
        log.warning(msg)
    return trend


def _selftouch_policy_class() -> type[PreTrainedPolicy]:
    from tasa_data.policies.modeling_tasa_selftouch import TasaSelftouchPolicy

    return TasaSelftouchPolicy


def _scalers(policy: Any) -> dict[str, Any]:
    return {STATE: policy.state_scaler, TACTILE: policy.tactile_scaler, ACTION: policy.action_scaler}


# =====================================================================================================
# Phase 2: motion LSTM
# =====================================================================================================


def sequence_tensors(arrays: EpisodeArrays, stats: dict, device: torch.device) -> dict[str, torch.Tensor]:
    """Whole episodes padded to the longest: state/tactile/action (E, L, dim), frame-aligned (action[:, t] is
    action[t], the command in force when q_t was read), and observation.state_is_pad (E, L)."""
    E, L = arrays.num_episodes, int(arrays.lengths.max())
    q = _normalize(arrays.state, stats[STATE])
    t = _normalize(arrays.tactile, stats[TACTILE])
    a = _normalize(arrays.action, stats[ACTION])
    Q = np.zeros((E, L, q.shape[1]), np.float32)
    T = np.zeros((E, L, t.shape[1]), np.float32)
    A = np.zeros((E, L, a.shape[1]), np.float32)
    pad = np.ones((E, L), bool)
    for k in range(E):
        sl = arrays.episode_slice(k)
        n = sl.stop - sl.start
        Q[k, :n], T[k, :n], A[k, :n] = q[sl], t[sl], a[sl]
        # Padding repeats the last frame (as lerobot does) and is masked out of the loss.
        Q[k, n:], T[k, n:], A[k, n:] = q[sl][-1], t[sl][-1], a[sl][-1]
        pad[k, :n] = False
    out = {STATE: Q, TACTILE: T, ACTION: A, f"{STATE}_is_pad": pad}
    return {k: torch.from_numpy(v).to(device) for k, v in out.items()}


def train_motion(opts: RunOptions, config: Any) -> dict[str, Any]:
    """Phase 2: teacher-forced next-step prediction with full BPTT over whole episodes; FCN frozen."""
    from tasa_data.policies.modeling_tasa_motion import TasaMotionPolicy
    from tasa_data.policies.processor_tasa_motion import make_tasa_motion_pre_post_processors

    device, resume_from, train, val, load_s = start_run(opts)
    policy, config, stats = build_or_resume(TasaMotionPolicy, config, train, resume_from, opts.seed, device)
    pre, post = make_tasa_motion_pre_post_processors(config, dataset_stats=stats)
    frozen_before = None
    if policy.selftouch is not None:
        frozen_before = {k: v.detach().clone() for k, v in policy.selftouch.state_dict().items()}

    data = sequence_tensors(train, stats, device)
    vdata = sequence_tensors(val, stats, device) if val is not None else None
    params = policy.get_optim_params()
    use_graph = opts.cuda_graph and device.type == "cuda"
    # Adam's fused kernel where torch has one (None: torch's default elsewhere); capturable for a CUDA graph.
    optim = torch.optim.Adam(
        params, lr=opts.lr, fused=True if device.type in ("cpu", "cuda") else None, capturable=use_graph
    )
    gen = torch.Generator(device="cpu")
    gen.manual_seed(opts.seed)
    torch.manual_seed(opts.seed)
    history: list[dict[str, Any]] = []
    epoch0 = 0
    if resume_from is not None:
        tensors, progress = checkpoints.load_training_state(resume_from)
        _load_adam(optim, params, tensors)
        gen.set_state(tensors["generator"])
        torch.set_rng_state(tensors["torch_rng"])
        epoch0, history = int(progress["epoch"]), list(progress["history"])
    E = data[STATE].shape[0]
    B = min(opts.batch_size, E)
    steps_per_epoch = math.ceil(E / B)
    frames_per_epoch = int((~data[f"{STATE}_is_pad"]).sum())

    def batch_of(d: dict[str, torch.Tensor], rows: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: v[rows] for k, v in d.items()}

    def validate(record: dict[str, Any]) -> None:
        if vdata is None:
            return
        policy.eval()
        with torch.no_grad():
            loss, m = policy.forward(vdata)
        policy.train()
        record.update(val_loss=float(loss), val_tactile_mse=m["tactile_mse"], val_action_mse=m["action_mse"])

    def checkpoint(epoch: int) -> None:
        tensors = _adam_tensors(optim, params)
        tensors.update(generator=gen.get_state(), torch_rng=torch.get_rng_state())
        checkpoints.save_checkpoint(
            opts.output_dir,
            epoch * steps_per_epoch,
            policy,
            pre,
            post,
            tensors,
            {"epoch": epoch, "history": history, "policy": "tasa_motion"},
        )

    policy.train()
    graph = MotionStepGraph(policy, optim, batch_of(data, torch.arange(B, device=device))) if use_graph else None
    if graph is not None:
        log.info("phase 2 step: forward, backward and Adam of a %d-sequence batch captured as one CUDA graph", B)
    bar = Progress(
        opts.epochs * steps_per_epoch, epoch0 * steps_per_epoch, opts.progress, f"tasa-train motion {config.variant}"
    )
    t_start = time.perf_counter()
    frames_done = 0
    last_loss = math.nan
    try:
        for epoch in range(epoch0, opts.epochs):
            perm = torch.randperm(E, generator=gen).to(device)
            losses = []
            for s in range(steps_per_epoch):
                t0 = time.perf_counter()
                rows = perm[s * B : (s + 1) * B]
                batch = batch_of(data, rows)
                if graph is not None and rows.numel() == B:
                    loss = graph.step(batch)
                else:
                    loss = policy.loss_terms(batch)[0]
                    optim.zero_grad(set_to_none=graph is None)
                    loss.backward()
                    optim.step()
                losses.append(float(loss.detach()))
                n_frames = int((~batch[f"{STATE}_is_pad"]).sum())
                frames_done += n_frames
                bar.update(1, losses[-1], n_frames / max(time.perf_counter() - t0, 1e-9))
            record: dict[str, Any] = {"epoch": epoch + 1, "train_loss": float(np.mean(losses))}
            last_loss = record["train_loss"]
            is_last = epoch + 1 == opts.epochs
            if is_last or (opts.eval_every and (epoch + 1) % opts.eval_every == 0):
                validate(record)
            history.append(record)
            if not is_last and opts.save_every and (epoch + 1) % opts.save_every == 0:
                checkpoint(epoch + 1)
    finally:
        bar.close()
    wall = time.perf_counter() - t_start
    if frozen_before is not None:
        after = policy.selftouch.state_dict()
        if any(not torch.equal(frozen_before[k], after[k]) for k in frozen_before):
            raise TrainingError("the frozen self-touch FCN changed during motion training (a bug: please report)")
    checkpoint(opts.epochs)
    final = opts.output_dir / checkpoints.PRETRAINED_DIR
    if final.exists():
        shutil.rmtree(final)
    checkpoints.save_pretrained(final, policy, pre, post)
    metrics = {
        "policy": "tasa_motion",
        "variant": config.variant,
        "dataset": str(opts.dataset_root),
        "device": device.type,
        "train_episodes": E,
        "frames_per_epoch": frames_per_epoch,
        "epochs": opts.epochs,
        "steps": opts.epochs * steps_per_epoch,
        "batch_size": B,
        "wall_s_this_run": wall,
        "frames_per_s": frames_done / wall if wall > 0 else 0.0,
        "cuda_graph": graph is not None,
        "dataset_load_s": load_s,
        "final_train_loss": last_loss,
        "convergence": _convergence(history, opts.epochs),
        "history": history,
    }
    vals = [h for h in history if "val_loss" in h]
    if vals:
        metrics.update(final_val_loss=vals[-1]["val_loss"], final_val_tactile_mse=vals[-1]["val_tactile_mse"])
    checkpoints.write_metrics(opts.output_dir, metrics)
    checkpoints.plot_curve(opts.output_dir, history, f"tasa_motion {config.variant}")
    return metrics


class MotionStepGraph:
    """Phase 2's whole step (forward, backward, Adam) captured as one CUDA graph over a static batch.

    The standard whole-network capture (torch.cuda.graphs): warm up on a side stream (which trains, so the
    weights and Adam state are saved before and restored after), capture with the gradients unset (the
    graph's backward then owns and overwrites them), then `step` copies a batch into the static tensors and
    replays. Needs Adam(capturable=True).
    """

    def __init__(self, policy: Any, optim: torch.optim.Optimizer, example: dict[str, torch.Tensor]) -> None:
        self.policy, self.optim = policy, optim
        self.static = {k: v.clone() for k, v in example.items()}
        params = [p for g in optim.param_groups for p in g["params"]]
        saved = [p.detach().clone() for p in params]
        saved_state = {p: {k: v.clone() for k, v in optim.state[p].items()} for p in params if p in optim.state}
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(3):
                optim.zero_grad(set_to_none=False)
                policy.loss_terms(self.static)[0].backward()
                optim.step()
        torch.cuda.current_stream().wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        # Gradients unset before capture: the captured backward then writes them (no accumulation on replay).
        optim.zero_grad(set_to_none=True)
        with torch.cuda.graph(self.graph):
            self.loss = policy.loss_terms(self.static)[0]
            self.loss.backward()
            optim.step()
        with torch.no_grad():
            for p, v in zip(params, saved):
                p.copy_(v)
            for p in params:  # a resumed run's Adam state back, a fresh run's zeroed
                for k, v in optim.state[p].items():
                    if torch.is_tensor(v):
                        v.copy_(saved_state[p][k]) if p in saved_state else v.zero_()

    def step(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        for k, v in batch.items():
            self.static[k].copy_(v)
        self.graph.replay()
        return self.loss.detach().clone()


def _adam_tensors(optim: torch.optim.Optimizer, params: list) -> dict[str, torch.Tensor]:
    out = {}
    for i, p in enumerate(params):
        st = optim.state.get(p, {})
        for key in ("exp_avg", "exp_avg_sq", "step"):
            if key in st:
                out[f"p{i}.{key}"] = torch.as_tensor(st[key]).detach().cpu()
    return out


def _load_adam(optim: torch.optim.Optimizer, params: list, tensors: dict[str, torch.Tensor]) -> None:
    for i, p in enumerate(params):
        if f"p{i}.exp_avg" in tensors:
            optim.state[p] = {
                "exp_avg": tensors[f"p{i}.exp_avg"].to(p.device),
                "exp_avg_sq": tensors[f"p{i}.exp_avg_sq"].to(p.device),
                "step": tensors[f"p{i}.step"].to(device=p.device, dtype=torch.float32),
            }
