"""Closed-loop rollout throughput: trials per second one at a time vs batched (`tasa-rollout --batch_size`).

  python benchmarks/bench_rollout.py                      # pencil, 1 cell x 10 trials of 200 ticks, 3 rounds
  python benchmarks/bench_rollout.py --quick              # 1 cell x 10 trials of 60 ticks, 1 round
  python benchmarks/bench_rollout.py --batch_size=25 --workers=2 --cells=5
  make bench BENCH=rollout

Three runs of the same trials (same seeds), one after the other in one process, each `run_rollouts` end to
end (worlds, policy, dataset writing), with an untrained rt_self motion checkpoint written as tasa-train
writes it (a tick costs the same whatever the weights):
- "before": one at a time as the rollouts ran before batching: torch's default threads, and each trial's
  fresh world reset and settled a second time;
- "one at a time": --batch_size=1 now (one torch thread, no second settle);
- "batched": --batch_size (and --workers).
The three alternate over --reps rounds and each figure is its best round (the machine's other load only
ever slows a run down).
Also reported: whether "one at a time" equals "before" bit for bit, the largest frame difference batched vs
before, and whether every outcome agrees. Wall times depend on the machine's load: `uptime` is printed
before and after.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))

from _common import parse_args, report  # noqa: E402


def _extra(ap) -> None:
    ap.add_argument("--task", default="pencil")
    ap.add_argument("--cells", type=int, default=1, help="cells of the task rolled out (in table order)")
    ap.add_argument("--trials", type=int, default=10, help="trials per cell")
    ap.add_argument("--steps", type=int, default=200, help="ticks per trial (the full protocol: 200)")
    ap.add_argument("--batch_size", type=int, default=10)
    ap.add_argument("--workers", type=int, default=1, help="processes for the batched run")
    ap.add_argument("--reps", type=int, default=3, help="rounds of the three runs (best round reported)")


def _uptime() -> str:
    return os.popen("uptime").read().strip()


def main() -> int:
    args = parse_args(__doc__.splitlines()[0], _extra)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from functools import partial

    import numpy as np
    from bench_inference import make_checkpoint

    from tasa_data.datasets.loading import load_episodes
    from tasa_data.datasets.sidecar import read_episodes
    from tasa_data.datasets.tasks import get_task
    from tasa_data.evaluation.policy_io import load_motion_controller
    from tasa_data.evaluation.rollout import SimTrialRunner, TrialResult, run_rollouts
    from tasa_data.sim.policy_rollout import rollout

    class BeforeRunner(SimTrialRunner):
        """The trial as it ran before batching: the fresh world reset (and its grip settled) again."""

        def run_trial(self, controller, condition, trial, seed) -> TrialResult:
            world = self._world([condition], [seed])
            controller.reset()
            return self._result(rollout(world, controller, self.steps, fps=self.fps, reset=True), seed)

    cells, steps, reps = (1, 60, 1) if args.quick else (args.cells, args.steps, args.reps)
    conds = list(get_task(args.task).conditions())[:cells]
    n = cells * args.trials
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = make_checkpoint(Path(tmp))
        ctrl = load_motion_controller(ckpt)
        profile = ctrl.policy.config.profile
        runner = SimTrialRunner(args.task, profile, steps=steps)
        runner.run_trials(ctrl, [(conds[0], 0, 99_999)])  # warm-up (imports, first compile) outside the timings
        runner.run_trial(ctrl, conds[0], 0, 99_999)
        batched = f"batched (batch {args.batch_size}, {args.workers} process{'es' if args.workers > 1 else ''})"
        runs = {
            "before": (BeforeRunner(args.task, profile, steps=steps), 1, 1, None),
            "one at a time": (runner, 1, 1, 1),
            batched: (runner, args.batch_size, args.workers, 1),
        }
        print("uptime before:", _uptime(), flush=True)
        wall: dict[str, float] = {}
        roots: dict[str, Path] = {}
        for rep in range(reps):
            for i, (label, (trial_runner, batch, workers, threads)) in enumerate(runs.items()):
                roots[label] = Path(tmp) / f"round{rep}_run{i}"
                t0 = time.perf_counter()
                run_rollouts(
                    trial_runner,
                    ctrl,
                    roots[label],
                    args.task,
                    "RT+Self",
                    conds,
                    args.trials,
                    seed=7000,
                    batch_size=batch,
                    workers=workers,
                    controller_factory=partial(load_motion_controller, ckpt),
                    threads=threads,
                )
                dt = time.perf_counter() - t0
                wall[label] = min(wall.get(label, dt), dt)
                print(f"round {rep + 1}, {label}: {n} trials in {dt:.1f} s", flush=True)
        print("uptime after:", _uptime(), flush=True)
        eps = {label: load_episodes(root, split=None) for label, root in roots.items()}
        outcomes = {label: [r.outcome for r in read_episodes(root)] for label, root in roots.items()}
        keys = ("state", "tactile", "action")
        same = all(np.array_equal(getattr(eps["before"], k), getattr(eps["one at a time"], k)) for k in keys)
        diff = max(float(np.abs(getattr(eps["before"], k) - getattr(eps[batched], k)).max()) for k in keys)
        agree = outcomes["before"] == outcomes["one at a time"] == outcomes[batched]
    what = f"{args.task} {cells}x{args.trials} trials of {steps} ticks"
    figures: list[tuple[str, float | int | str, str, str]] = [
        (f"{what}, {label}", n / w, "trials/s", f"best of {reps}") for label, w in wall.items()
    ]
    figures.append(("speed-up, batched vs before", wall["before"] / wall[batched], "x", ""))
    figures.append(("speed-up, batched vs one at a time", wall["one at a time"] / wall[batched], "x", ""))
    figures.append(("one at a time equals before, bit for bit", "yes" if same else "NO", "", "yes"))
    figures.append(("largest frame difference, batched vs before", f"{diff:.1e}", "", "float32 rounding"))
    figures.append(("every outcome agrees", "yes" if agree else "NO", "", "yes"))
    try:
        figures.append(("load average (1 min) at the end", os.getloadavg()[0], "", ""))
    except OSError:
        pass
    report("rollout", figures, args.json)
    return 0 if agree else 1


if __name__ == "__main__":
    raise SystemExit(main())
