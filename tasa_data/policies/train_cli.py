"""tasa-train: the paper's two training phases on a toolkit dataset, fast (`selftouch`, then `motion`).

    tasa-train selftouch --dataset.root=data/self_touch --output_dir=runs/selftouch
    tasa-train motion --dataset.root=data/pencil --selftouch.path=runs/selftouch/pretrained_model \
        --variant=rt_self --output_dir=runs/pencil_rt_self

Defaults are the paper's schedules (batch 100 / lr 1e-3 / 20,000 epochs; batch 300 / lr 1e-3 / 6,000
epochs); `--epochs=N` shortens a run (the demo uses a few dozen). Nothing runs on import.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tasa_data.cli import CliError, Subcommand, run_subcommands


@dataclass
class DatasetArgs:
    # Local root of the LeRobot dataset written by the toolkit (its sidecar gives the train/test split).
    root: str = ""
    # Episodes to train on ("train" split by default; "none" trains on every episode).
    train_split: str = "train"
    # Episodes for periodic validation ("none" disables it).
    val_split: str = "test"
    # Leave out episodes whose sidecar outcome is "failure" (failed demonstrations teach the wrong motion).
    skip_failed: bool = True


@dataclass
class CommonArgs:
    dataset: DatasetArgs = field(default_factory=DatasetArgs)
    # Run folder (must be new unless --resume=true): checkpoints/, pretrained_model/, metrics.json, curve.
    output_dir: str = ""
    # cpu, cuda, cuda:N or auto (a GPU when one is visible).
    device: str = "auto"
    # torch.compile phase 1's training step (inductor, C++ wrapper on CPU): "auto" compiles on CPU when the run
    # has at least 50 million samples to train and a C++ compiler is found (the paper's schedule does; the demo's
    # runs do not); "true" or "false" force it. The first call builds: about 90 s for the default 25 steps per call
    # on a quiet 2-core CPU; then about 3.6x a plain PyTorch loop against 2.1x eager (docs/training.md). Kernels are
    # cached per process unless TORCHINDUCTOR_CACHE_DIR is set; a failed build falls back to the eager step.
    compile: str = "auto"
    # On CUDA: capture each phase's whole training step as one CUDA graph and replay it (false: eager steps).
    cuda_graph: bool = True
    seed: int = 0
    # Validate on the test split every N epochs (0: only at the end).
    eval_every: int = 0
    # Write a resumable checkpoint every N epochs (0: only at the end).
    save_every: int = 0
    # Continue the run in --output_dir from its last checkpoint.
    resume: bool = False
    # tqdm progress bar with loss and throughput.
    progress: bool = True
    # torch CPU threads (0: torch's default). One is fastest for these small models on a shared CPU: with two
    # threads a descheduled worker stalls every op (measured 20x slower on a loaded 2-core machine).
    threads: int = 1
    # Hand profile of the dataset: "default" (index + thumb) or "four_finger"; "dataset" reads the sidecar.
    hand: str = "dataset"
    # Upload the final pretrained_model/ to the Hugging Face Hub as --repo_id (opt-in; off by default).
    push_to_hub: bool = False
    # Hub model repo (user/name) for --push_to_hub.
    repo_id: str = ""
    # With --push_to_hub: make the Hub repo private.
    private: bool = True
    log_level: str = "INFO"


@dataclass
class SelftouchArgs(CommonArgs):
    epochs: int = 20_000
    batch_size: int = 100
    lr: float = 1e-3
    # Command paired with q_t: "prev" (action[t], the target in force when q_t was read; default) or "same"
    # (action[t+1], the command emitted at tick t); docs/training.md, "Command pairing".
    pairing: str = "prev"
    # Auxiliary output: "state" (reconstruct q_t), "command" or "none"; and its loss weight.
    aux_target: str = "state"
    aux_loss_weight: float = 1.0
    tactile_loss_weight: float = 1.0
    dropout: float = 0.2
    # Training steps fused into one call of the (compiled) step.
    steps_per_call: int = 25


@dataclass
class SelftouchPath:
    # pretrained_model folder of a tasa-train selftouch run (needed by rt_self and rt_ext).
    path: str = ""


@dataclass
class MotionArgs(CommonArgs):
    epochs: int = 6_000
    batch_size: int = 300
    lr: float = 1e-3
    # rt_self [q, s_hat, T] (st-rnn), rt_only [q, T] (t-rnn), rt_ext [q, T, T - s_hat].
    variant: str = "rt_self"
    selftouch: SelftouchPath = field(default_factory=SelftouchPath)
    # "predicted": s_hat from the frozen FCN on the predicted joints (paper); "measured": on the sensors.
    selftouch_source: str = "predicted"
    # The command the closed loop's FCN gets while training: "predicted", the model's own (paper, as deployed);
    # "recorded", the demonstration's.
    selftouch_command: str = "predicted"
    tactile_loss_weight: float = 1.0
    state_loss_weight: float = 1.0
    action_loss_weight: float = 1.0
    input_noise_std: float = 0.05
    # x = a * sensor + (1 - a) * prediction while training (1.0: teacher forcing).
    train_mix: float = 1.0


def _split(name: str) -> str | None:
    return None if name.lower() in ("none", "all", "") else name


def _run_options(cfg: CommonArgs, epochs: int, batch_size: int, lr: float, steps_per_call: int = 1):
    from tasa_data.policies.training import RunOptions

    if not cfg.dataset.root:
        raise CliError("--dataset.root is required (the local folder of a toolkit dataset)")
    if not Path(cfg.dataset.root).exists():
        raise CliError(f"--dataset.root={cfg.dataset.root} does not exist")
    if not cfg.output_dir:
        raise CliError("--output_dir is required (a new folder for checkpoints, metrics and the curve)")
    if epochs <= 0 or batch_size <= 0 or lr <= 0:
        raise CliError("--epochs, --batch_size and --lr must be positive")
    return RunOptions(
        dataset_root=Path(cfg.dataset.root),
        output_dir=Path(cfg.output_dir),
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        seed=cfg.seed,
        device=cfg.device,
        compile=_compile_choice(cfg.compile),
        cuda_graph=cfg.cuda_graph,
        eval_every=cfg.eval_every,
        save_every=cfg.save_every,
        resume=cfg.resume,
        progress=cfg.progress,
        threads=cfg.threads,
        steps_per_call=steps_per_call,
        train_split=_split(cfg.dataset.train_split),
        val_split=_split(cfg.dataset.val_split),
        exclude_outcomes=("failure",) if cfg.dataset.skip_failed else (),
    )


_COMPILE_CHOICES: dict[str, bool | None] = {"auto": None, "true": True, "false": False}


def _compile_choice(value: str | bool) -> bool | None:
    """--compile: "auto" (None: RunOptions decides by the run's length), "true" or "false"."""
    key = str(value).strip().lower()
    if key not in _COMPILE_CHOICES:
        raise CliError(f"--compile={value}: use auto, true or false")
    return _COMPILE_CHOICES[key]


def _profile(cfg: CommonArgs):
    from tasa_data.datasets import sidecar
    from tasa_data.hand import HandProfile, get_profile

    if cfg.hand != "dataset":
        try:
            return get_profile(cfg.hand)
        except ValueError as e:
            raise CliError(str(e)) from None
    info = sidecar.read_dataset_info(cfg.dataset.root)
    d = info.get("hand_profile") or info.get("profile")
    return HandProfile.from_dict(d) if isinstance(d, dict) else get_profile("default")


def _check_push(cfg: CommonArgs) -> None:
    if cfg.push_to_hub and "/" not in cfg.repo_id:
        raise CliError("--push_to_hub needs --repo_id=user/name (the Hub model repo to create or update)")


def _push(cfg: CommonArgs) -> None:
    if not cfg.push_to_hub:
        return
    from tasa_data.datasets.hub import HubPushError, push_checkpoint

    try:
        push_checkpoint(Path(cfg.output_dir) / "pretrained_model", cfg.repo_id, private=cfg.private)
    except HubPushError as e:
        raise CliError(str(e)) from None


def _report(metrics: dict) -> None:
    import logging

    log = logging.getLogger("tasa_data.policies.train_cli")
    shown = {k: v for k, v in metrics.items() if k != "history"}
    log.info("done: %s", ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in shown.items()))


def run_selftouch(cfg: SelftouchArgs) -> int:
    # SelftouchSettings, not TasaSelftouchConfig: lerobot is imported when the first checkpoint is written, so a
    # fresh run reaches its first step after torch and the dataset alone (docs/training.md, "Speed").
    from tasa_data.policies.training import SelftouchSettings, TrainingError, train_selftouch

    _check_push(cfg)
    opts = _run_options(cfg, cfg.epochs, cfg.batch_size, cfg.lr, cfg.steps_per_call)
    try:
        config = SelftouchSettings(
            profile=_profile(cfg),
            pairing=cfg.pairing,
            aux_target=cfg.aux_target,
            aux_loss_weight=cfg.aux_loss_weight,
            tactile_loss_weight=cfg.tactile_loss_weight,
            dropout=cfg.dropout,
            optimizer_lr=cfg.lr,
        )
        _report(train_selftouch(opts, config))
    except (TrainingError, ValueError) as e:
        raise CliError(str(e)) from None
    _push(cfg)
    return 0


def run_motion(cfg: MotionArgs) -> int:
    from tasa_data.policies.configuration_tasa_motion import TasaMotionConfig
    from tasa_data.policies.training import TrainingError, train_motion

    _check_push(cfg)
    opts = _run_options(cfg, cfg.epochs, cfg.batch_size, cfg.lr)
    if cfg.variant != "rt_only" and not cfg.selftouch.path and not cfg.resume:
        raise CliError(f"--variant={cfg.variant} needs --selftouch.path=<tasa-train selftouch run>/pretrained_model")
    try:
        config = TasaMotionConfig(
            device="cpu",
            variant=cfg.variant,
            selftouch_path=cfg.selftouch.path or None,
            selftouch_source=cfg.selftouch_source,
            selftouch_command=cfg.selftouch_command,
            tactile_loss_weight=cfg.tactile_loss_weight,
            state_loss_weight=cfg.state_loss_weight,
            action_loss_weight=cfg.action_loss_weight,
            input_noise_std=cfg.input_noise_std,
            train_mix=cfg.train_mix,
            optimizer_lr=cfg.lr,
            push_to_hub=False,
        )
        config.set_profile(_profile(cfg))
        _report(train_motion(opts, config))
    except (TrainingError, ValueError, FileNotFoundError) as e:
        raise CliError(str(e)) from None
    _push(cfg)
    return 0


COMMANDS: dict[str, Subcommand] = {
    "selftouch": (SelftouchArgs, run_selftouch, "phase 1: the self-touch FCN on a self-touch dataset"),
    "motion": (MotionArgs, run_motion, "phase 2: the motion LSTM (rt_self / rt_only / rt_ext) on a task dataset"),
}


def main(argv: Sequence[str] | None = None) -> int:
    return run_subcommands(COMMANDS, "tasa-train", argv)


if __name__ == "__main__":
    raise SystemExit(main())
