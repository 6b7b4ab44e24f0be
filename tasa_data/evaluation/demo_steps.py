"""The evaluation half of `make demo`: self-touch figure, rollouts, success table, PCA and an .rrd in one folder.

tasa_data/demo.py (the recorder's) records the data and trains both phases, then calls
`evaluation_pipeline(...)` with the checkpoints; each step is also usable alone. Every step prints one
progress line and returns the paths it wrote, so the demo can list them at the end.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tasa_data.hand import DEFAULT_PROFILE, HandProfile

# A few pencil conditions: two train cells and two test cells (one test diameter, one test angle).
DEMO_CONDITIONS: tuple[dict, ...] = (
    {"diameter": 2.0, "angle": 0},
    {"diameter": 0.7, "angle": -20},
    {"diameter": 1.4, "angle": 0},
    {"diameter": 2.0, "angle": 10},
)

Progress = Callable[[str], None]


@dataclass
class DemoArtifacts:
    """What the evaluation steps wrote (paths), and the headline numbers."""

    files: dict[str, Path] = field(default_factory=dict)
    numbers: dict = field(default_factory=dict)

    def describe(self) -> str:
        width = max((len(k) for k in self.files), default=0)
        return "\n".join(f"  {k:<{width}}  {p}" for k, p in self.files.items())

    def save(self, path: str | Path) -> Path:
        """Write the paths and numbers as JSON (atomically: temporary file, then rename), for a resumed demo."""
        path = Path(path)
        doc = {"files": {k: str(p) for k, p in self.files.items()}, "numbers": self.numbers}
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc, indent=2, default=str) + "\n", encoding="utf-8")
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> DemoArtifacts:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
        return cls({k: Path(p) for k, p in doc["files"].items()}, doc.get("numbers", {}))


def _step(progress: Progress, name: str, t0: float) -> None:
    progress(f"[demo] {name} done in {time.monotonic() - t0:.0f} s")


def selftouch_step(
    selftouch_root: str | Path,
    selftouch_ckpt: str | Path,
    out: str | Path,
    n_boot: int = 300,
    progress: Progress = print,
) -> DemoArtifacts:
    """r / error statistics on the self-touch test split, the RT / Self / Error figure and its JSON."""
    from tasa_data.evaluation.plots import plot_selftouch
    from tasa_data.evaluation.policy_io import load_selftouch_predictor
    from tasa_data.evaluation.selftouch_eval import evaluate_selftouch, format_summary, pick_episodes, write_report

    t0 = time.monotonic()
    out = Path(out)
    report, episodes = evaluate_selftouch(selftouch_root, load_selftouch_predictor(selftouch_ckpt), n_boot=n_boot)
    profile = HandProfile.from_dict(report["profile"])
    png = plot_selftouch(pick_episodes(episodes, []), profile, out / "selftouch.png", fps=report["fps"])
    report["figure"] = str(png)
    js = write_report(report, out / "selftouch_metrics.json")
    progress(format_summary(report))
    _step(progress, "self-touch evaluation", t0)
    return DemoArtifacts({"self-touch figure": png, "self-touch metrics": js}, {"selftouch": report["tips"]})


def rollout_step(
    motion_ckpts: Mapping[str, str | Path],
    out: str | Path,
    task: str = "pencil",
    conditions: Sequence[dict] = DEMO_CONDITIONS,
    trials: int = 3,
    steps: int | None = None,
    seed: int = 0,
    progress: Progress = print,
) -> DemoArtifacts:
    """Roll out each named motion checkpoint (e.g. {"RT only": ..., "RT+Self": ...}) on the simulated rig."""
    from tasa_data.evaluation.policy_io import load_motion_controller
    from tasa_data.evaluation.rollout import SimTrialRunner, run_rollouts

    t0 = time.monotonic()
    arts = DemoArtifacts()
    for name, path in motion_ckpts.items():
        controller = load_motion_controller(path)
        profile = controller.policy.config.profile
        runner = SimTrialRunner(task, profile, steps=steps)
        root = Path(out) / f"rollouts_{name.replace(' ', '_').replace('+', 'plus').lower()}"
        summary = run_rollouts(
            runner,
            controller,
            root,
            task,
            name,
            conditions,
            trials,
            seed,
            str(path),
            controller.variant,
            profile,
            progress=lambda m: progress(f"[demo] rollout {m}"),
        )
        arts.files[f"rollouts {name}"] = root
        arts.numbers[name] = {"successes": summary.successes, "trials": summary.trials}
    _step(progress, "rollouts", t0)
    return arts


def table_step(
    rollout_roots: Sequence[str | Path], names: Sequence[str], out: str | Path, progress: Progress = print
) -> DemoArtifacts:
    """The success table (Markdown, PNG, JSON) of the rollouts, policies side by side, with a Fisher test."""
    from tasa_data.evaluation.cli import write_tables

    t0 = time.monotonic()
    out = Path(out)
    summary = write_tables([str(r) for r in rollout_roots], list(names), out)
    _step(progress, "success table", t0)
    return DemoArtifacts(
        {"success table": out / "success_table.md", "success table figure": out / "success_table.png"},
        {"table": summary},
    )


def pca_step(
    task_root: str | Path, selftouch_ckpt: str | Path | None, out: str | Path, progress: Progress = print
) -> DemoArtifacts:
    """PCA of initial-step features (case A vs case B) over the episodes of a task dataset."""
    from tasa_data.evaluation.pca_eval import pca_analysis
    from tasa_data.evaluation.policy_io import load_selftouch_predictor

    t0 = time.monotonic()
    out = Path(out)
    predictor = load_selftouch_predictor(selftouch_ckpt) if selftouch_ckpt else None
    report = pca_analysis(task_root, predictor, out / "pca.png")
    (out / "pca.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    _step(progress, "PCA", t0)
    return DemoArtifacts({"PCA figure": out / "pca.png", "PCA scores": out / "pca.json"}, {"pca": report["cases"]})


def rrd_step(
    dataset_root: str | Path,
    episode: int,
    out_rrd: str | Path,
    selftouch_ckpt: str | Path | None = None,
    progress: Progress = print,
) -> DemoArtifacts:
    """One episode logged to an .rrd (joints, heatmaps, 3-D force arrows, timing; + Self and Error)."""
    from tasa_data.viz.cli import PolicyRef, VizConfig, log_dataset_episode

    t0 = time.monotonic()
    cfg = VizConfig(
        root=str(dataset_root), episode=episode, save=str(out_rrd), policy=PolicyRef(path=str(selftouch_ckpt or ""))
    )
    path = log_dataset_episode(cfg)
    if path is None:  # log_dataset_episode returns the file whenever cfg.save names one
        raise RuntimeError(f"the Rerun recording was not written to {out_rrd}")
    _step(progress, "Rerun recording", t0)
    return DemoArtifacts({"Rerun recording": Path(path)})


def evaluation_pipeline(
    out: str | Path,
    selftouch_root: str | Path,
    selftouch_ckpt: str | Path,
    motion_ckpts: Mapping[str, str | Path],
    task_root: str | Path | None = None,
    task: str = "pencil",
    conditions: Sequence[dict] = DEMO_CONDITIONS,
    trials: int = 3,
    steps: int | None = None,
    progress: Progress = print,
    profile: HandProfile = DEFAULT_PROFILE,
) -> DemoArtifacts:
    """Every evaluation artifact of the demo into `out`; returns their paths (print `.describe()`)."""
    out = Path(out)
    arts = DemoArtifacts()
    for part in (
        selftouch_step(selftouch_root, selftouch_ckpt, out / "selftouch", progress=progress),
        rollouts := rollout_step(motion_ckpts, out, task, conditions, trials, steps, progress=progress),
        table_step(
            [rollouts.files[f"rollouts {n}"] for n in motion_ckpts],
            list(motion_ckpts),
            out / "table",
            progress=progress,
        ),
        pca_step(
            task_root or rollouts.files[f"rollouts {next(iter(motion_ckpts))}"],
            selftouch_ckpt,
            out / "pca",
            progress=progress,
        ),
        rrd_step(
            selftouch_root,
            _first_test_episode(selftouch_root),
            out / "selftouch_episode.rrd",
            selftouch_ckpt,
            progress=progress,
        ),
    ):
        arts.files.update(part.files)
        arts.numbers.update(part.numbers)
    (out / "demo_numbers.json").write_text(json.dumps(arts.numbers, indent=2, default=str) + "\n", encoding="utf-8")
    arts.files["all numbers"] = out / "demo_numbers.json"
    return arts


def _first_test_episode(root: str | Path) -> int:
    from tasa_data.datasets.sidecar import read_episodes

    recs = read_episodes(root)
    tests = [r.episode_index for r in recs if r.split == "test"]
    return tests[0] if tests else (recs[0].episode_index if recs else 0)
