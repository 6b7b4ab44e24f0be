"""report.md: every number of a reproduction in one Markdown page beside its figures.

Sections: the run (command sizes, machine, load, wall time per step and in total), each training run's
optimiser steps and whether its loss had flattened, self-touch r per tip with intervals, the success table
of each task in the paper's layout, the totals with Wilson intervals and Fisher's exact tests (per task and
over tasks) beside the paper's own totals, the PCA separation scores.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tasa_data.evaluation.reproduce.markers import Markers
from tasa_data.evaluation.reproduce.plan import ReproducePlan
from tasa_data.evaluation.reproduce.rollouts import variant_name
from tasa_data.evaluation.reproduce.selftouch import selftouch_dir
from tasa_data.evaluation.reproduce.separation import nuisance_path, pca_dir
from tasa_data.evaluation.reproduce.steps import Step
from tasa_data.evaluation.reproduce.success import table_dir, totals_path
from tasa_data.evaluation.reproduce.train import demo_outcomes, motion_run, selftouch_run
from tasa_data.policies.convergence import STILL_IMPROVING_DROP, trend_verdict

# The paper's totals (method.md section 5): RT only vs RT+Self, k / n.
PAPER_TOTALS = {"clip": ((42, 60), (57, 60)), "coin": ((61, 90), (83, 90)), "pencil": ((66, 250), (146, 250))}
PAPER_R = {"index": 0.98, "thumb": 0.96}


def _utc() -> str:
    return dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _load() -> tuple[float, float, float]:
    try:
        return os.getloadavg()
    except OSError:  # not available on this system
        nan = float("nan")
        return (nan, nan, nan)


def machine() -> dict:
    """Where the run ran: host, OS, Python, CPU cores and the accelerator torch sees (if any)."""
    d = {
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_cores": os.cpu_count(),
    }
    try:
        import torch

        d["torch"] = torch.__version__
        d["accelerator"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none (CPU)"
    except ImportError:
        d["accelerator"] = "unknown (no torch)"
    return d


@dataclass
class RunInfo:
    """This invocation: when it started and ended, the load then, the steps it ran (the others were skipped)."""

    started: str
    load_start: tuple[float, float, float]
    t0: float
    workers: int
    wall_s: float = 0.0
    ended: str = ""
    load_end: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ran: list[str] = field(default_factory=list)

    @classmethod
    def start(cls, plan: ReproducePlan) -> RunInfo:
        return cls(_utc(), _load(), time.monotonic(), plan.workers)

    def finish(self, ran: Sequence[str]) -> RunInfo:
        self.wall_s = time.monotonic() - self.t0
        self.ended = _utc()
        self.load_end = _load()
        self.ran = list(ran)
        return self


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _rel(plan: ReproducePlan, path: Path) -> str:
    return os.path.relpath(path, plan.out)


def _p(p: float) -> str:
    return f"{p:.3g}"


def _loads(t: Sequence[float]) -> str:
    return " / ".join(f"{v:.2f}" for v in t)


def run_section(plan: ReproducePlan, markers: Markers, steps: Sequence[Step], info: RunInfo) -> list[str]:
    m = machine()
    ran = [s.name for s in steps if s.name in info.ran]
    lines = [
        "## Run",
        "",
        f"- size: **{plan.size}**; simulator preset **{plan.preset}**; output folder `{plan.out}`",
        f"- this invocation: {info.started} to {info.ended}, {info.wall_s:.0f} s wall; ran {len(ran)} of "
        f"{len(steps)} steps (the others were complete from an earlier run)",
        f"- machine: {m['host']}, {m['platform']}, Python {m['python']}, {m['cpu_cores']} CPU cores, "
        f"accelerator {m['accelerator']}; simulation workers {info.workers}",
        f"- load average (1 / 5 / 15 min): {_loads(info.load_start)} at the start, {_loads(info.load_end)} at the end",
        "",
        "| step | wall s | load at its end (1 / 5 / 15 min) | finished (UTC) | this run |",
        "|---|---|---|---|---|",
    ]
    total = 0.0
    by_phase: dict[str, float] = {}
    for s in steps:
        mk = markers.read(s.name) or {}
        wall = float(mk.get("wall_s", 0.0))
        total += wall
        by_phase[s.phase] = by_phase.get(s.phase, 0.0) + wall
        when = dt.datetime.fromtimestamp(mk["finished_at"], dt.UTC).strftime("%H:%M:%S") if mk else "–"
        load = _loads(mk["load"]) if mk.get("load") else "–"
        lines.append(f"| {s.name} | {wall:.1f} | {load} | {when} | {'yes' if s.name in info.ran else 'skipped'} |")
    lines.append(f"| **total** | **{total:.0f}** | | | |")
    lines.append("")
    lines.append("Per phase: " + ", ".join(f"{k} {v:.0f} s" for k, v in by_phase.items()) + ".")
    return lines


def _trend_cell(trend: dict | None) -> str:
    verdict = trend_verdict(trend)
    return "–" if trend is None or verdict is None else f"{100 * trend['relative_drop']:+.1f} % ({verdict})"


def training_section(plan: ReproducePlan) -> list[str]:
    """Per training run: epochs, optimiser steps, wall time, final loss and the loss trend at the end."""
    runs = [("self-touch FCN", selftouch_run(plan))]
    runs += [(f"{task} {variant_name(v)}", motion_run(plan, task, v)) for task in plan.tasks for v in plan.variants]
    lines = [
        "## Training runs",
        "",
        "Loss trend: how much lower the mean training loss was over the last tenth of the epochs than over the "
        f"tenth before it; above {100 * STILL_IMPROVING_DROP:.0f} % the run was cut while still learning (the paper "
        "trains 20,000 and 6,000 epochs).",
        "",
        "| run | epochs | optimiser steps | batch | wall (s) | final training loss | loss trend at the end |",
        "|---|---|---|---|---|---|---|",
    ]
    found = False
    for name, run in runs:
        m = _read(run / "metrics.json")
        if m is None:
            continue
        found = True
        lines.append(
            f"| {name} | {m['epochs']} | {m['steps']} | {m['batch_size']} | {m['wall_s_this_run']:.0f} | "
            f"{m['final_train_loss']:.5f} | {_trend_cell(m.get('convergence'))} |"
        )
    return lines if found else ["## Training runs", "", "(none finished yet)"]


def selftouch_section(plan: ReproducePlan) -> list[str]:
    rep = _read(selftouch_dir(plan) / "selftouch_metrics.json")
    if rep is None:
        return ["## Self-touch prediction", "", "(not evaluated)"]
    lines = [
        "## Self-touch prediction (phase 1)",
        "",
        f"Held-out ({rep['split']}) episodes: {rep['n_episodes']} ({rep['n_frames']} frames); self-contact "
        f"segments from {'+'.join(rep['contact_source'])}. Pearson r on self-contact frames with 95 % bootstrap "
        "intervals over contact segments; the paper reports r about 0.98 (index) and 0.96 (thumb) without "
        "saying which r.",
        "",
        "| tip | r summed trace | r all channels | r Fz | segments | typical / peak error (a.u.) | "
        "typical / peak contact (a.u.) | paper r |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for tip, t in rep["tips"].items():
        rs = [f"{t[k]['r']:.3f} [{t[k]['ci_low']:.3f}, {t[k]['ci_high']:.3f}]" for k in ("r_sum", "r_all", "r_fz")]
        e = t["error"]
        paper = next((f"{v:.2f}" for k, v in PAPER_R.items() if k in tip), "–")
        lines.append(
            f"| {tip} | {' | '.join(rs)} | {t['r_sum']['n_segments']} | {e['typical_error']:.1f} / "
            f"{e['peak_error']:.1f} | {e['typical_contact']:.1f} / {e['peak_contact']:.1f} | {paper} |"
        )
    lines += ["", f"![RT, Self and Error]({_rel(plan, selftouch_dir(plan) / 'selftouch.png')})"]
    return lines


def success_section(plan: ReproducePlan) -> list[str]:
    names = [variant_name(v) for v in plan.variants]
    lines = [
        "## Success per condition (phase 2, closed loop)",
        "",
        "Each cell is k/n trials; rows and columns as in the paper's tables, (t) marks a test row or column and "
        "* a test cell; demonstrations were recorded on the training cells only. Totals carry Wilson 95 % "
        "intervals; each pair of policies gets a two-sided Fisher exact test.",
    ]
    for task, sizes in plan.tasks.items():
        md = table_dir(plan, task) / "success_table.md"
        lines += ["", f"### {task}", ""]
        try:
            ok, n = demo_outcomes(plan, task)
            used = "the successful ones" if ok else "all of them (none succeeded)"
            lines += [
                f"Expert demonstrations: {ok}/{n} successful, {sizes.demos_per_cell} per training cell x "
                f"{sizes.demo_steps} steps; the policies learnt from {used}. Trials: {sizes.trials} per cell per "
                f"variant, {sizes.trial_steps} steps each.",
                "",
            ]
        except (OSError, ValueError):
            pass
        lines.append(md.read_text(encoding="utf-8").rstrip() if md.exists() else "(no table)")
        lines += ["", f"![{task} success]({_rel(plan, table_dir(plan, task) / 'success_table.png')})"]
    tot = _read(totals_path(plan))
    summaries = {t: _read(table_dir(plan, t) / "success_table.json") for t in plan.tasks}
    lines += [
        "",
        "### Totals and Fisher's exact test",
        "",
        "| task | " + " | ".join(names) + " | Fisher p (two-sided) | paper RT only vs RT+Self |",
        "|---|" + "---|" * len(names) + "---|---|",
    ]

    def fmt(r: dict) -> str:
        if not r["n"]:
            return "no trials"
        return f"{r['k']}/{r['n']} = {100 * r['rate']:.0f}% [{100 * r['wilson_low']:.0f}-{100 * r['wilson_high']:.0f}%]"

    def fisher(doc: dict) -> str:
        return "; ".join(f"{f['a']} vs {f['b']}: p = {_p(f['p_value'])}" for f in doc.get("fisher", [])) or "–"

    for task, s in summaries.items():
        if s is None:
            continue
        paper = PAPER_TOTALS.get(task)
        paper_txt = f"{paper[0][0]}/{paper[0][1]} vs {paper[1][0]}/{paper[1][1]}" if paper else "–"
        cells = [fmt(s["policies"][n]["total"]) for n in names]
        lines.append(f"| {task} | {' | '.join(cells)} | {fisher(s)} | {paper_txt} |")
    if tot is not None:
        cells = [fmt(tot["policies"][n]) for n in names]
        lines.append(f"| **all tasks** | {' | '.join(cells)} | {fisher(tot)} | 169/400 vs 286/400 |")
    return lines


def pca_section(plan: ReproducePlan) -> list[str]:
    lines = [
        "## PCA of initial-step features",
        "",
        "One point per RT+Self trial (the first frame comes before the policy acts, so every variant's trials "
        "give the same points), coloured by cell. Case A uses [q, T] (the RT-only input), case B [q, s_hat, T]. "
        "Silhouette in [-1, 1] (higher: tighter, better separated cells) on PC1-2 and on all z-scored "
        "dimensions; LDA: stratified cross-validated accuracy of a shrinkage LDA on all dimensions (chance "
        "1 / cells).",
        "",
        "| task | case | trials | cells | silhouette PC1-2 | silhouette all dims | LDA CV accuracy | chance |",
        "|---|---|---|---|---|---|---|---|",
    ]
    figures = []
    for task in plan.tasks:
        rep = _read(pca_dir(plan, task) / "pca.json")
        if rep is None:
            lines.append(f"| {task} | (not computed) | | | | | | |")
            continue
        for c in rep["cases"]:
            n_cells = len(c.get("classes") or {})
            chance = f"{1 / n_cells:.3f}" if n_cells else "–"
            lines.append(
                f"| {task} | {c['case']} | {c['n_points']} | {n_cells or '–'} | {c['silhouette_pca']:.3f} | "
                f"{c['silhouette_full']:.3f} | {c['cv_accuracy']:.3f} | {chance} |"
            )
        figures.append(f"![{task} PCA]({_rel(plan, pca_dir(plan, task) / 'pca.png')})")
    return [*lines, "", *figures]


def grip_section(plan: ReproducePlan) -> list[str]:
    lines = [
        "## Grip spread and self-touch prediction",
        "",
        "The premise of RT + Self: the raw tactile mixes a grip force that varies between trials with the "
        "object's touch, and s_hat follows the grip. Per tip, on the RT+Self trials: grip CV (within-cell std / "
        "mean of the summed tactile, mean over cells), condition share (between-cell share of its variance), r "
        "of summed s_hat with summed tactile within cells (cell means removed), and the within-cell std of s_hat "
        "over that of the tactile.",
        "",
        "| task | frames | tip | trials | cells | grip CV | condition share | s_hat tracks grip r "
        "| s_hat / tactile std |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for task in plan.tasks:
        rep = _read(nuisance_path(plan, task))
        if rep is None:
            lines.append(f"| {task} | (not computed) | | | | | | | |")
            continue
        for when, r in rep.items():
            for tip, f in r["tips"].items():
                lines.append(
                    f"| {task} | {when.replace('_', ' ')} | {tip} | {r['trials']} | {r['cells']} | "
                    f"{f['grip_cv']:.3f} | {f['condition_share']:.2f} | {f['s_hat_tracks_grip_r']:.2f} | "
                    f"{f['s_hat_within_std_ratio']:.2f} |"
                )
    return lines


def write_report(plan: ReproducePlan, markers: Markers, steps: Sequence[Step], info: RunInfo) -> Path:
    """report.md in plan.out (written atomically); returns its path."""
    parts = [
        [
            "# TaSA reproduction report",
            "",
            'The paper\'s evaluation protocol (docs/evaluation.md, "Reproduce the paper") on the simulated rig: '
            "a test bed for the pipeline, not a claim about the real tasks.",
        ],
        run_section(plan, markers, steps, info),
        training_section(plan),
        selftouch_section(plan),
        success_section(plan),
        pca_section(plan),
        grip_section(plan),
    ]
    text = "\n\n".join("\n".join(p) for p in parts) + "\n"
    path = plan.path("report.md")
    tmp = path.with_suffix(".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path
