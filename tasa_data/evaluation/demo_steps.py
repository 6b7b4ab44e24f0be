"""The evaluation half of `make demo`: what the reproduction wrote, gathered under names, plus a Rerun recording.

tasa_data/demo.py records a few episodes through the real recorder, then runs the paper's protocol at its
"demo" size (tasa_data.evaluation.reproduce); `rrd_step` logs a held-out self-touch episode to an .rrd and
`collect_artifacts` lists the files and headline numbers the demo prints at the end.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from tasa_data.evaluation.reproduce.plan import ReproducePlan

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


def rrd_path(plan: ReproducePlan) -> Path:
    return plan.path("results", "selftouch_episode.rrd")


def rrd_step(plan: ReproducePlan) -> None:
    """A held-out self-touch episode logged to an .rrd (joints, heatmaps, 3-D force arrows, timing; + Self
    and Error from the trained FCN)."""
    from tasa_data.evaluation.reproduce.generate import self_touch_root
    from tasa_data.evaluation.reproduce.train import selftouch_ckpt
    from tasa_data.viz.cli import PolicyRef, VizConfig, log_dataset_episode

    root = self_touch_root(plan)
    cfg = VizConfig(
        root=str(root),
        episode=first_test_episode(root),
        save=str(rrd_path(plan)),
        policy=PolicyRef(path=str(selftouch_ckpt(plan))),
    )
    if log_dataset_episode(cfg) is None:  # log_dataset_episode returns the file whenever cfg.save names one
        raise RuntimeError(f"the Rerun recording was not written to {rrd_path(plan)}")


def first_test_episode(root: str | Path) -> int:
    from tasa_data.datasets.sidecar import read_episodes

    recs = read_episodes(root)
    tests = [r.episode_index for r in recs if r.split == "test"]
    return tests[0] if tests else (recs[0].episode_index if recs else 0)


def _json(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def collect_artifacts(plan: ReproducePlan, task: str = "pencil") -> DemoArtifacts:
    """The reproduction's files under the demo's names, and its headline numbers in results/demo_numbers.json."""
    from tasa_data.evaluation.reproduce.selftouch import selftouch_dir
    from tasa_data.evaluation.reproduce.separation import pca_dir
    from tasa_data.evaluation.reproduce.success import table_dir, totals_path

    st, tables, pca = selftouch_dir(plan), table_dir(plan, task), pca_dir(plan, task)
    arts = DemoArtifacts(
        {
            "report": plan.path("report.md"),
            "self-touch figure": st / "selftouch.png",
            "self-touch metrics": st / "selftouch_metrics.json",
            "success table": tables / "success_table.md",
            "success table figure": tables / "success_table.png",
            "PCA figure": pca / "pca.png",
            "PCA scores": pca / "pca.json",
            "Rerun recording": rrd_path(plan),
        }
    )
    arts.numbers = {
        "selftouch": _json(st / "selftouch_metrics.json")["tips"],
        "table": _json(tables / "success_table.json"),
        "totals": _json(totals_path(plan)),
        "pca": _json(pca / "pca.json")["cases"],
    }
    numbers = plan.path("results", "demo_numbers.json")
    numbers.write_text(json.dumps(arts.numbers, indent=2, default=str) + "\n", encoding="utf-8")
    arts.files["all numbers"] = numbers
    return arts
