"""Steps that simulate data: the self-touch episodes (phase 1) and the expert's demonstrations per task.

Both call `tasa-sim generate` in-process. An episode depends only on its seed, so a batch cut short is topped
up from its first missing seed instead of being simulated again.
"""

from __future__ import annotations

from pathlib import Path

from tasa_data.evaluation.reproduce.commands import run_command, say
from tasa_data.evaluation.reproduce.plan import ReproducePlan

SELF_TOUCH_SEED = 1000
TASK_SEEDS = {"clip": 3000, "coin": 4000, "pencil": 2000}


def self_touch_root(plan: ReproducePlan) -> Path:
    return plan.path("data", "self_touch")


def task_root(plan: ReproducePlan, task: str) -> Path:
    return plan.path("data", task)


def dataset_outputs(root: Path) -> list[Path]:
    return [root / "meta" / "info.json"]


def cell_label(condition: dict) -> str:
    return "_".join(f"{k}{v}" for k, v in condition.items())


def _generated_seeds(root: Path) -> set[int]:
    from tasa_data.datasets.sidecar import read_episodes

    if not (root / "meta" / "info.json").exists():
        return set()
    return {int(r.extra.get("seed", -1)) for r in read_episodes(root) if "preset" in r.extra}


def _generate(
    plan: ReproducePlan, root: Path, task: str, seed: int, episodes: int, steps: int, condition: dict
) -> None:
    from tasa_data.sim.cli import main as sim_main

    have = _generated_seeds(root)
    first = next((s for s in range(seed, seed + episodes) if s not in have), None)
    if first is None:
        return
    n = seed + episodes - first
    workers = min(plan.workers, max(1, n // 4))
    run_command(
        "tasa-sim",
        sim_main,
        [
            "generate",
            f"--root={root}",
            f"--task={task}",
            f"--episodes={n}",
            f"--steps={steps}",
            f"--seed={first}",
            f"--preset={plan.preset}",
            f"--workers={workers}",
            # One process: chunks of up to 25 (the log shows the progress); several: a few chunks per worker.
            f"--batch_size={min(25, n) if workers == 1 else max(1, min(25, -(-n // (2 * workers))))}",
            f"--log_level={'INFO' if plan.progress else 'WARNING'}",
        ]
        + [f"--condition.{k}={v}" for k, v in condition.items()],
    )


def generate_self_touch(plan: ReproducePlan) -> None:
    """Self-touch episodes with the simulated operator (no object): the FCN's data; every 10th is held out."""
    _generate(
        plan, self_touch_root(plan), "self_touch", SELF_TOUCH_SEED, plan.self_touch_episodes, plan.self_touch_steps, {}
    )


def demo_batches(plan: ReproducePlan, task: str) -> list[tuple[str, int, dict]]:
    """(part name, first seed, condition) of each training cell's demonstrations."""
    base = TASK_SEEDS.get(task, 5000)
    cells = plan.tasks[task].train_cells(task)
    return [(f"generate/{task}/{cell_label(c)}", base + 100 * i, c) for i, c in enumerate(cells)]


def generate_demos(plan: ReproducePlan, task: str, seed: int, condition: dict) -> None:
    """The expert's demonstrations (DART noise) on one training cell of a task."""
    sizes = plan.tasks[task]
    _generate(plan, task_root(plan, task), task, seed, sizes.demos_per_cell, sizes.demo_steps, condition)
    say(f"  {task} {cell_label(condition)}: {sizes.demos_per_cell} demonstrations")
