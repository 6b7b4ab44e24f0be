"""`tasa-rollout`: run a trained motion policy for every condition of a task and record labelled trials.

    tasa-rollout --policy.path=ckpt/motion_rt_self --task=pencil --rig=sim --trials=10 --out=eval/pencil_rt_self
    tasa-rollout --policy.path=ckpt/motion_rt_only --task=pencil --rig=real --config_path=rig.yaml \
        --conditions='[{"diameter": 0.7, "angle": -20}]'

On the simulated rig the outcome is the simulator's success predicate; on the real rig the hand returns
to its home pose after each trial and the person at the rig is asked for the verdict. In the simulator
--batch_size trials run side by side in one world with one batched policy call per tick (1: one at a
time), and --workers processes can share the batches; the records do not depend on either (beyond float32
rounding between one at a time and batched, docs/evaluation.md).
"""

from __future__ import annotations

import ast
import json
import logging
from dataclasses import dataclass, field
from functools import partial

from tasa_data.cli import CliError, run_main
from tasa_data.recorders.rig_config import RigConfig

log = logging.getLogger(__name__)


@dataclass
class MotionPolicyRef:
    # Checkpoint folder of a trained tasa_motion policy (lerobot pretrained format).
    path: str = ""


@dataclass
class RolloutConfig:
    policy: MotionPolicyRef = field(default_factory=MotionPolicyRef)
    # Task of the catalogue (pencil, coin, clip).
    task: str = "pencil"
    # "sim" (simulated world, predicate outcome) or "real" (the devices below, your verdict).
    rig: str = "sim"
    # Per-device backend and driver config for --rig=real, as for tasa-record (usually --config_path rig.yaml).
    devices: RigConfig = field(default_factory=RigConfig)
    # Trials per condition.
    trials: int = 10
    # JSON list of conditions, e.g. '[{"diameter": 0.7, "angle": -20}]'; empty: every condition of the task.
    conditions: str = ""
    # Evaluation dataset to write (created or appended).
    out: str = "eval/rollout"
    # Name of the policy in the success table; empty: from its variant (RT only, RT+Self, RT+Ext).
    name: str = ""
    # Ticks per trial; 0: the task's episode length.
    steps: int = 0
    seed: int = 0
    # --rig=sim: trials simulated side by side in one world, one batched policy call per tick (1: one at a time).
    batch_size: int = 10
    # --rig=sim: processes sharing the batches, each with its own copy of the policy (1: this process only).
    workers: int = 1
    sim_preset: str = "default"
    log_level: str = "INFO"


def _conditions(raw: str) -> list[dict] | None:
    if not raw:
        return None
    try:
        value = json.loads(raw)
    except json.JSONDecodeError as e:
        try:  # the config parser reads the JSON as YAML and hands over its Python repr (single quotes)
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            msg = f'--conditions is not valid JSON ({e}); e.g. \'[{{"diameter": 0.7, "angle": -20}}]\''
            raise CliError(msg) from None
    if isinstance(value, dict):
        value = [value]
    if not isinstance(value, list) or not all(isinstance(c, dict) for c in value):
        raise CliError("--conditions must be a JSON list of objects, one per condition")
    return value


def _main(cfg: RolloutConfig) -> int:
    from tasa_data.datasets.tasks import UnknownConditionError
    from tasa_data.evaluation.policy_io import PolicyLoadError, load_motion_controller
    from tasa_data.evaluation.rollout import (
        VARIANT_NAMES,
        RigTrialRunner,
        RolloutError,
        SimTrialRunner,
        parse_conditions,
        run_rollouts,
    )

    if not cfg.policy.path:
        raise CliError("--policy.path is required: a trained tasa_motion checkpoint")
    if cfg.trials <= 0:
        raise CliError(f"--trials must be positive, got {cfg.trials}")
    if cfg.batch_size <= 0 or cfg.workers <= 0:
        raise CliError(f"--batch_size and --workers must be positive, got {cfg.batch_size} and {cfg.workers}")
    try:
        conditions = parse_conditions(cfg.task, _conditions(cfg.conditions))
        controller = load_motion_controller(cfg.policy.path)
    except (UnknownConditionError, PolicyLoadError) as e:
        raise CliError(str(e)) from None
    profile = controller.policy.config.profile
    name = cfg.name or VARIANT_NAMES.get(controller.variant, controller.variant or "policy")
    steps = cfg.steps or None

    def progress(msg: str) -> None:
        print(msg, flush=True)

    try:

        def roll(runner, batch_size=1, workers=1):
            return run_rollouts(
                runner,
                controller,
                cfg.out,
                cfg.task,
                name,
                conditions,
                cfg.trials,
                cfg.seed,
                cfg.policy.path,
                controller.variant,
                profile,
                progress=progress,
                batch_size=batch_size,
                workers=workers,
                controller_factory=partial(load_motion_controller, cfg.policy.path),
            )

        if cfg.rig == "sim":
            runner = SimTrialRunner(cfg.task, profile, cfg.sim_preset, steps)
            summary = roll(runner, cfg.batch_size, cfg.workers)
        elif cfg.rig == "real":
            summary = _run_real(cfg, profile, steps, conditions, roll, RigTrialRunner)
        else:
            raise CliError(f"--rig={cfg.rig!r}: choose sim or real")
    except RolloutError as e:
        raise CliError(str(e)) from None
    print(f"{name}: {summary.successes}/{summary.trials} successes; {len(summary.episodes)} episodes in {summary.root}")
    return 0


def _run_real(cfg, profile, steps, conditions, roll, runner_cls):
    """Connect the real rig for the whole run; `roll(runner)` does the trials."""
    from tasa_data.recorders.rig import Rig
    from tasa_data.recorders.rig_context import RigError

    try:
        with Rig(cfg.devices, profile=profile, task=cfg.task, condition=conditions[0], seed=cfg.seed) as rig:
            rig.wait_ready()
            return roll(runner_cls(rig, cfg.task, profile, steps))
    except RigError as e:
        raise CliError(str(e)) from None


def main(argv: list[str] | None = None) -> int:
    return run_main(_main, RolloutConfig, "tasa-rollout", argv)


if __name__ == "__main__":
    raise SystemExit(main())
