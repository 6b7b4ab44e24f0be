"""Policy rollouts: every condition of a task, n trials each, each trial saved as a labelled evaluation episode.

Two trial runners share one loop (`run_rollouts`):
- `SimTrialRunner`: the simulated world (tasa_data.sim.policy_rollout); the outcome is the simulator's
  geometric success predicate; seeds depend only on (condition, trial), so two policies meet the same
  trials. With a batched controller (`step_batch`, as `MotionController`) `batch_size` trials run side by
  side in one `World(B, ...)`, one policy call per tick for all of them, and `workers` processes can share
  the batches; a trial's record is the same whatever its batch (tests/test_eval_rollout.py);
- `RigTrialRunner`: a connected `Rig` (real devices) driven at the dataset rate; after each trial the hand
  is brought back to its home pose slowly (the safe stop) and the person's verdict is asked.

Each trial becomes an episode of an evaluation dataset with outcome success/failure and
`extra = {"policy": name, "policy_path", "variant", "trial", "seed"}`; `tasa-eval table` tallies them.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable, Generator, Iterator, Sequence
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from itertools import pairwise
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


class BatchController(Controller, Protocol):
    """A controller that also drives B trials at once: row b of every call after `reset()` is trial b."""

    def step_batch(self, q: np.ndarray, tactile: np.ndarray) -> np.ndarray: ...


# Trials per World in a simulated run (one cell of the paper's protocol); 1 runs them one at a time.
DEFAULT_BATCH_SIZE = 10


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

    def __reduce__(self) -> tuple[Any, ...]:
        # For worker processes: the task spec holds functions, so a runner travels as its arguments.
        return (type(self), (self.task.name, self.profile, self.preset, self.steps, self.fps))

    def _world(self, conditions: list[dict], seeds: list[int]) -> Any:
        from tasa_data.sim.world import World

        try:
            return World(len(seeds), self.profile, self.preset, seeds=seeds, task=self.task.name, conditions=conditions)
        except ImportError as e:
            raise RolloutError(f"the simulator cannot run task {self.task.name!r} ({e})") from None

    @staticmethod
    def _result(rollout: Any, seed: int) -> TrialResult:
        gt = {k: np.asarray(v) for k, v in rollout.ground_truth.items() if k != "baseline"}
        return TrialResult(dict(rollout.frames), rollout.success, gt, seed)

    def run_trial(self, controller: Controller, condition: dict, trial: int, seed: int) -> TrialResult:
        from tasa_data.sim.policy_rollout import rollout

        world = self._world([condition], [seed])
        controller.reset()
        # A fresh world is already at its start (gripped and settled): no second settle.
        return self._result(rollout(world, controller, self.steps, fps=self.fps, reset=False), seed)

    def run_trials(self, controller: BatchController, trials: Sequence[tuple[dict, int, int]]) -> list[TrialResult]:
        """(condition, trial, seed) trials side by side in one world, the controller batched over them."""
        from tasa_data.sim.policy_rollout import rollout_batch

        world = self._world([c for c, _, _ in trials], [s for _, _, s in trials])
        controller.reset()
        outs = rollout_batch(world, controller.step_batch, self.steps, fps=self.fps, reset=False)
        return [self._result(out, s) for out, (_, _, s) in zip(outs, trials)]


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


def trial_batches(n: int, batch_size: int) -> list[tuple[int, int]]:
    """(start, stop) of consecutive batches of at most batch_size over n trials, their sizes as even as can be."""
    if n <= 0:
        return []
    k = -(-n // max(1, int(batch_size)))
    return list(pairwise(i * n // k for i in range(k + 1)))


TrialJob = tuple[dict, int, int]  # (condition, trial, seed)


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """torch's intra-op threads set to n inside the block, then restored (None, or torch not imported: as is).

    A policy tick is a few small GEMMs: on a busy machine a second thread only waits for a core (with torch's
    default two threads, trials ran 3x slower on a loaded 2-core machine, docs/evaluation.md). One thread
    also fixes the batched GEMMs' rounding: with two, a batch's last bits came out differently.
    """
    torch = sys.modules.get("torch")
    if n is None or torch is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# A worker process's runner and controller (its own copy, loaded once by _init_worker).
_WORKER: dict[str, Any] = {}


def _init_worker(runner: Any, controller_factory: Callable[[], Any]) -> None:
    import torch

    torch.set_num_threads(1)  # one core per worker (see torch_threads)
    _WORKER["runner"], _WORKER["controller"] = runner, controller_factory()


def _run_batch_in_worker(jobs: list[TrialJob]) -> list[TrialResult]:
    return _WORKER["runner"].run_trials(_WORKER["controller"], jobs)


def _trial_results(
    runner: TrialRunner,
    controller: Controller,
    jobs: list[TrialJob],
    batch_size: int,
    workers: int,
    controller_factory: Callable[[], Any] | None,
) -> Generator[TrialResult]:
    """The trials' results in job order: one at a time, in batches, or in batches over worker processes."""
    run_trials = getattr(runner, "run_trials", None)
    if run_trials is None or not callable(getattr(controller, "step_batch", None)) or batch_size <= 1:
        for cond, trial, s in jobs:  # a rig, or a controller that drives one trial at a time
            yield runner.run_trial(controller, cond, trial, s)
        return
    chunks = [jobs[a:b] for a, b in trial_batches(len(jobs), batch_size)]
    if workers <= 1 or len(chunks) <= 1 or controller_factory is None:
        for chunk in chunks:
            yield from run_trials(controller, chunk)
        return
    from tasa_data.workers import spawn_pool

    pool = spawn_pool(min(workers, len(chunks)), _init_worker, (runner, controller_factory))
    try:
        futures = [pool.submit(_run_batch_in_worker, chunk) for chunk in chunks]
        for future in futures:
            yield from future.result()
    finally:
        pool.shutdown(cancel_futures=True)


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
    batch_size: int = DEFAULT_BATCH_SIZE,
    workers: int = 1,
    controller_factory: Callable[[], Any] | None = None,
    threads: int | None = 1,
) -> RolloutSummary:
    """Run `trials` trials per condition and save each as an evaluation episode; returns the tally.

    With a runner that has `run_trials` (the simulator) and a controller with `step_batch`, the trials run
    `batch_size` at a time in one world (consecutive trials, across cells); with `workers` > 1 and a
    `controller_factory` (a picklable callable giving each worker process its own controller) the batches
    are shared by that many processes. Episodes are written in (condition, trial) order whatever the
    batching, and each trial's record is the same (it depends only on its seed). The trials run with
    `threads` torch threads (`torch_threads`; workers always one; None leaves torch's setting).
    """
    from tasa_data.datasets.sidecar import EpisodeRecord
    from tasa_data.datasets.writer import DatasetWriter

    spec = get_task(task)
    conds = parse_conditions(task, conditions)
    all_conds = list(spec.conditions())
    jobs = [(cond, trial, trial_seed(seed, all_conds.index(cond), trial)) for cond in conds for trial in range(trials)]
    written: list[int] = []
    wins = k = 0
    results = _trial_results(runner, controller, jobs, batch_size, workers, controller_factory)
    with (
        torch_threads(threads),
        DatasetWriter(out_root, task, fps=fps, profile=profile, rig=runner.rig_kind) as writer,
        closing(results),
    ):
        for (cond, trial, s), result in zip(jobs, results, strict=True):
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
            if trial == trials - 1:
                wins += k
                msg = f"{policy_name}: {spec.condition_label(cond)} {k}/{trials}"
                log.info(msg)
                if progress is not None:
                    progress(msg)
                k = 0
    return RolloutSummary(Path(out_root), policy_name, written, wins, trials * len(conds))
