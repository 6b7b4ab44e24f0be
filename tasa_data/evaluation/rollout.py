"""Policy rollouts: every condition of a task, n trials each, each trial saved as a labelled evaluation episode.

Two trial runners share one loop (`run_rollouts`):
- `SimTrialRunner`: the simulated world (tasa_data.sim.policy_rollout.rollout); the outcome is the simulator's
  geometric success predicate; seeds depend only on (condition, trial), so two policies meet the same
  trials;
- `RigTrialRunner`: a connected `Rig` (real devices) driven at the dataset rate; after each trial the hand
  is brought back to its home pose slowly (the safe stop) and the person's verdict is asked.

Each trial becomes an episode of an evaluation dataset with outcome success/failure and
`extra = {"policy": name, "policy_path", "variant", "trial", "seed"}`; `tasa-eval table` tallies them.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from tasa_data.datasets.tasks import get_task
from tasa_data.hand import DEFAULT_PROFILE, TIMING_STREAMS, HandProfile, timing_key

log = logging.getLogger(__name__)

VARIANT_NAMES = {"rt_only": "RT only", "rt_self": "RT+Self", "rt_ext": "RT+Ext"}


class RolloutError(RuntimeError):
    """A rollout cannot run as asked (no object simulation, bad condition list, rig not ready)."""


class Controller(Protocol):
    def reset(self) -> None: ...
    def __call__(self, q: np.ndarray, tactile: np.ndarray) -> np.ndarray: ...


@dataclass
class TrialResult:
    """One trial: frames (dataset contract keys), ground truth (sim only), outcome."""

    frames: dict[str, np.ndarray]
    success: bool | None
    ground_truth: dict[str, np.ndarray] = field(default_factory=dict)
    seed: int = 0


class TrialRunner(Protocol):
    rig_kind: str

    def run_trial(self, controller: Controller, condition: dict, trial: int, seed: int) -> TrialResult: ...


def trial_seed(base: int, condition_index: int, trial: int) -> int:
    """The seed of a trial: fixed by its condition and number, so every policy faces the same trials."""
    return int(base) + 1000 * int(condition_index) + int(trial)


class SimTrialRunner:
    """Trials in the simulated world, no wire: fast and deterministic."""

    rig_kind = "sim"

    def __init__(
        self,
        task: str,
        profile: HandProfile = DEFAULT_PROFILE,
        preset: str = "default",
        steps: int | None = None,
        fps: float = 10.0,
    ) -> None:
        self.task = get_task(task)
        if not self.task.axes:
            raise RolloutError(f"task {task!r} has no success predicate to roll out against; use an object task")
        self.profile = profile
        self.preset = preset
        self.steps = int(steps or self.task.episode_steps)
        self.fps = float(fps)

    def run_trial(self, controller: Controller, condition: dict, trial: int, seed: int) -> TrialResult:
        from tasa_data.sim.policy_rollout import rollout
        from tasa_data.sim.world import World

        try:
            world = World(1, self.profile, self.preset, seeds=[seed], task=self.task.name, conditions=[condition])
        except ImportError as e:
            raise RolloutError(f"the simulator cannot run task {self.task.name!r} ({e})") from None
        controller.reset()
        result = rollout(world, controller, self.steps, fps=self.fps, reset=True)
        gt = {k: np.asarray(v) for k, v in result.ground_truth.items() if k != "baseline"}
        return TrialResult(dict(result.frames), result.success, gt, seed)


def ask_verdict(prompt: Callable[[str], str] = input) -> bool | None:
    """Ask the person at the rig: y (success), n (failure) or r (redo the trial; returns None)."""
    while True:
        answer = prompt("trial outcome? [y] success  [n] failure  [r] redo: ").strip().lower()
        if answer in ("y", "yes", "s"):
            return True
        if answer in ("n", "no", "f"):
            return False
        if answer in ("r", "redo"):
            return None


class RigTrialRunner:
    """Trials on a connected rig: 10 Hz closed loop, safe stop to the home pose, the person's verdict.

    rig: a connected `tasa_data.recorders.rig.Rig` (or anything with `.hand` (state(), target(),
    set_targets(q)) and `.xela` (latest())). prompt: how to ask the person (input by default).
    """

    rig_kind = "real"

    def __init__(
        self,
        rig: Any,
        task: str,
        profile: HandProfile = DEFAULT_PROFILE,
        steps: int | None = None,
        fps: float = 10.0,
        prompt: Callable[[str], str] = input,
        return_s: float = 2.0,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.rig = rig
        self.task = get_task(task)
        self.profile = profile
        self.steps = int(steps or self.task.episode_steps)
        self.period = 1.0 / float(fps)
        self.prompt = prompt
        self.return_s = return_s
        self.sleep = sleep
        self.rig_kind = getattr(rig, "kind", "real")

    def _observe(self) -> tuple[np.ndarray, np.ndarray, int, int]:
        active = list(self.profile.active_joint_indices)
        st = self.rig.hand.state()
        tac = self.rig.xela.latest()
        if st is None or tac is None:
            raise RolloutError("the hand or the XELA stream has no sample: check that both are connected")
        return (
            st.q[active].astype(np.float32),
            tac.values.reshape(-1).astype(np.float32),
            st.timestamp_ns,
            tac.timestamp_ns,
        )

    def safe_stop(self) -> None:
        """Move the target from where it is to the home pose over `return_s` seconds, then hold there."""
        q_now, *_ = self._observe()
        home = self.profile.home_pose
        steps = max(1, round(self.return_s / self.period))
        for k in range(1, steps + 1):
            self.rig.hand.set_targets(self.profile.clip_to_limits(q_now + (home - q_now) * k / steps))
            self.sleep(self.period)

    def run_trial(self, controller: Controller, condition: dict, trial: int, seed: int) -> TrialResult:
        label = self.task.condition_label(condition)
        while True:
            self.prompt(f"set up {label} (trial {trial + 1}) and press Enter to start ")
            controller.reset()
            rows: dict[str, list] = {k: [] for k in ("observation.state", "observation.tactile", "action")}
            for s in TIMING_STREAMS:
                rows[timing_key(s)] = []
            q_cmd = None
            try:
                t_next = time.monotonic()
                for _ in range(self.steps):
                    tick = time.monotonic_ns()
                    q, tactile, q_ns, t_ns = self._observe()
                    target = self.rig.hand.target()
                    in_force = q if target is None else target[0][list(self.profile.active_joint_indices)]
                    q_cmd = self.profile.clip_to_limits(np.asarray(controller(q, tactile), dtype=np.float64))
                    self.rig.hand.set_targets(q_cmd)
                    rows["observation.state"].append(q)
                    rows["observation.tactile"].append(tactile)
                    rows["action"].append(np.asarray(in_force, dtype=np.float32))
                    stamps = {"tick": tick, "follower": q_ns, "tactile": t_ns, "action": tick, "leader": tick}
                    for s in TIMING_STREAMS:
                        rows[timing_key(s)].append([stamps[s]])
                    t_next += self.period
                    self.sleep(max(0.0, t_next - time.monotonic()))
            finally:
                self.safe_stop()
            verdict = ask_verdict(self.prompt)
            if verdict is not None:
                frames = {k: np.asarray(v) for k, v in rows.items()}
                return TrialResult(frames, verdict, {}, seed)
            log.info("trial %d of %s is redone", trial + 1, label)


def parse_conditions(task_name: str, conditions: Sequence[dict] | None) -> list[dict]:
    """The conditions to roll out: the given subset (validated), else every condition of the task."""
    task = get_task(task_name)
    if conditions:
        return [task.validate(c) for c in conditions]
    return list(task.conditions())


@dataclass
class RolloutSummary:
    root: Path
    policy: str
    episodes: list[int]
    successes: int
    trials: int


def run_rollouts(
    runner: TrialRunner,
    controller: Controller,
    out_root: str | Path,
    task: str,
    policy_name: str,
    conditions: Sequence[dict] | None = None,
    trials: int = 10,
    seed: int = 0,
    policy_path: str = "",
    variant: str = "",
    profile: HandProfile = DEFAULT_PROFILE,
    fps: int = 10,
    progress: Callable[[str], None] | None = None,
) -> RolloutSummary:
    """Run `trials` trials per condition and save each as an evaluation episode; returns the tally."""
    from tasa_data.datasets.sidecar import EpisodeRecord
    from tasa_data.datasets.writer import DatasetWriter

    spec = get_task(task)
    conds = parse_conditions(task, conditions)
    all_conds = list(spec.conditions())
    written: list[int] = []
    wins = 0
    with DatasetWriter(out_root, task, fps=fps, profile=profile, rig=runner.rig_kind) as writer:
        for cond in conds:
            ci = all_conds.index(cond)
            k = 0
            for trial in range(trials):
                s = trial_seed(seed, ci, trial)
                result = runner.run_trial(controller, cond, trial, s)
                frames: dict[str, Any] = {**result.frames, "task": spec.task_string(cond)}
                outcome = "success" if result.success else "failure"
                record = EpisodeRecord(
                    episode_index=writer.num_episodes,
                    task=task,
                    condition=cond,
                    outcome=outcome,
                    extra={
                        "policy": policy_name,
                        "policy_path": policy_path,
                        "variant": variant,
                        "trial": trial,
                        "seed": s,
                        "evaluation": True,
                    },
                )
                written.append(writer.write_episode(frames, record, ground_truth=result.ground_truth or None))
                k += bool(result.success)
            wins += k
            msg = f"{policy_name}: {spec.condition_label(cond)} {k}/{trials}"
            log.info(msg)
            if progress is not None:
                progress(msg)
    return RolloutSummary(Path(out_root), policy_name, written, wins, trials * len(conds))
