"""Success tables: one per task in the paper's layout, then the totals over tasks, with Wilson intervals and
Fisher's exact test of each pair of policies (per task and in total).

`write_table(roots, policies, out)` is also what `tasa-eval table` writes (Markdown, PNG, JSON).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from tasa_data.evaluation.reproduce.plan import ReproducePlan
from tasa_data.evaluation.reproduce.rollouts import rollout_root, variant_name


class TableError(ValueError):
    """Evaluation datasets that cannot be tabulated together; the message says what to change."""


def read_trials(roots: Sequence[str | Path]) -> list:
    """The sidecar records of evaluation datasets (one per trial)."""
    from tasa_data.datasets.sidecar import read_episodes

    records = []
    for root in roots:
        if not (Path(root) / "meta" / "info.json").exists():
            raise TableError(f"{root} is not a dataset (no meta/info.json)")
        records.extend(read_episodes(root))
    return records


def write_table(roots: Sequence[str | Path], policies: Sequence[str], out: str | Path) -> tuple[str, dict]:
    """Tally evaluation datasets (one task) into success_table.md / .png / .json under `out`; returns
    (Markdown, summary)."""
    from tasa_data.datasets.tasks import get_task
    from tasa_data.evaluation.tables import table_from_records

    records = read_trials(roots)
    tasks = sorted({r.task for r in records})
    if len(tasks) != 1:
        raise TableError(f"the datasets hold tasks {tasks or 'none'}: tabulate one task at a time")
    table = table_from_records(get_task(tasks[0]), records, order=list(policies) or None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md = table.to_markdown()
    (out / "success_table.md").write_text(md, encoding="utf-8")
    table.to_png(out / "success_table.png")
    summary = table.summary()
    (out / "success_table.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return md, summary


def table_dir(plan: ReproducePlan, task: str) -> Path:
    return plan.path("results", "tables", task)


def totals_path(plan: ReproducePlan) -> Path:
    return plan.path("results", "tables", "totals.json")


def task_table(plan: ReproducePlan, task: str) -> None:
    """The task's success table (every variant side by side) with its Fisher tests."""
    roots = [rollout_root(plan, task, v) for v in plan.variants]
    md, _ = write_table(roots, [variant_name(v) for v in plan.variants], table_dir(plan, task))
    print(md, flush=True)


def totals(per_task: Mapping[str, dict], names: Sequence[str]) -> dict:
    """Totals over tasks per policy (Wilson) and Fisher's exact test of each pair on them."""
    from tasa_data.evaluation.stats import fisher_exact, rate

    counts = {n: [0, 0] for n in names}
    for summary in per_task.values():
        for n in names:
            t = summary["policies"][n]["total"]
            counts[n][0] += t["k"]
            counts[n][1] += t["n"]
    out: dict = {"tasks": list(per_task), "policies": {n: rate(k, m).to_dict() for n, (k, m) in counts.items()}}
    out["fisher"] = [
        {"a": a, "b": b, **fisher_exact(counts[a][0], counts[a][1], counts[b][0], counts[b][1]).to_dict()}
        for i, a in enumerate(names)
        for b in names[i + 1 :]
        if counts[a][1] and counts[b][1]
    ]
    return out


def total_table(plan: ReproducePlan) -> None:
    """Totals over every task of the plan, written as results/tables/totals.json."""
    per_task = {
        task: json.loads((table_dir(plan, task) / "success_table.json").read_text(encoding="utf-8"))
        for task in plan.tasks
    }
    doc = totals(per_task, [variant_name(v) for v in plan.variants])
    path = totals_path(plan)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    for name, r in doc["policies"].items():
        print(f"  total {name}: {r['k']}/{r['n']}", flush=True)
