"""The task catalogue: TaSA's tasks, their condition axes and values, and the paper's train/test splits.

One `Task` per task of the paper (method.md section 4). A condition is a dict from axis name to one of
that axis' values, e.g. `{"diameter": 0.7, "angle": -20}` for the pencil. The split of a condition is the
paper's; self-touch has no conditions and splits by episode (every `test_every`-th episode is held out).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

SPLITS = ("train", "test")
OUTCOMES = ("success", "failure", "unlabelled")

Condition = dict[str, Any]


class UnknownConditionError(ValueError):
    """A condition that is not in the task catalogue (wrong axis, or a value the task does not have)."""


@dataclass(frozen=True)
class Axis:
    """One condition axis: its name, its values in the paper's order, and the unit shown to people."""

    name: str
    values: tuple[Any, ...]
    unit: str = ""
    description: str = ""

    def parse(self, raw: Any) -> Any:
        """The catalogue value equal to `raw` (a CLI string like "0.7" or "-20" is accepted)."""
        for v in self.values:
            if raw == v or str(raw).strip() == str(v):
                return v
            if isinstance(v, float | int) and not isinstance(v, bool):
                try:
                    if abs(float(raw) - float(v)) < 1e-9:
                        return v
                except (TypeError, ValueError):
                    pass
        raise UnknownConditionError(
            f"{self.name}={raw!r} is not a condition of this task; valid values: "
            + ", ".join(f"{v}{self.unit}" for v in self.values)
        )


@dataclass(frozen=True)
class Task:
    """A TaSA task: condition axes, the split rule, a task string and the default episode length."""

    name: str
    axes: tuple[Axis, ...]
    is_train: Callable[[Condition], bool]
    describe: Callable[[Condition], str]
    episode_steps: int
    summary: str = ""
    test_every: int = 0  # only for condition-less tasks: every n-th episode is test (0: all train)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes)

    def axis(self, name: str) -> Axis:
        for a in self.axes:
            if a.name == name:
                return a
        raise UnknownConditionError(
            f"task {self.name!r} has no condition axis {name!r}; axes: {', '.join(self.axis_names) or 'none'}"
        )

    def conditions(self) -> Iterator[Condition]:
        """Every condition of the task in the paper's table order."""
        for values in itertools.product(*(a.values for a in self.axes)):
            yield dict(zip(self.axis_names, values))

    def validate(self, condition: dict[str, Any] | None) -> Condition:
        """The catalogue form of `condition`; raises UnknownConditionError listing the valid values."""
        condition = dict(condition or {})
        unknown = [k for k in condition if k not in self.axis_names]
        if unknown:
            raise UnknownConditionError(
                f"task {self.name!r} has no condition axis {', '.join(map(repr, unknown))}; "
                f"axes: {', '.join(self.axis_names) or 'none'}"
            )
        missing = [a.name for a in self.axes if a.name not in condition]
        if missing:
            raise UnknownConditionError(
                f"task {self.name!r} needs a value for {', '.join(missing)}; "
                + "; ".join(f"{a.name}: {', '.join(map(str, a.values))}" for a in self.axes if a.name in missing)
            )
        return {a.name: a.parse(condition[a.name]) for a in self.axes}

    def split(self, condition: dict[str, Any] | None, episode_index: int = 0) -> str:
        """The paper's split ("train" or "test") of a condition (or, for self-touch, of an episode)."""
        cond = self.validate(condition)
        if not self.axes:
            return "test" if self.test_every and (episode_index % self.test_every == self.test_every - 1) else "train"
        return "train" if self.is_train(cond) else "test"

    def task_string(self, condition: dict[str, Any] | None) -> str:
        """The natural-language task string stored in each frame; it names the condition."""
        return self.describe(self.validate(condition))

    def condition_label(self, condition: dict[str, Any] | None) -> str:
        """A short label for tables and plots, e.g. "diameter=0.7 angle=-20"."""
        cond = self.validate(condition)
        return " ".join(f"{k}={v}" for k, v in cond.items()) or "none"


def _pencil_train(c: Condition) -> bool:
    return c["diameter"] in (0.7, 1.3, 2.0) and c["angle"] in (-20, 0, 20)


def _signed(angle: int) -> str:
    return f"{angle:+d}" if angle else "0"


TASKS: dict[str, Task] = {
    "self_touch": Task(
        name="self_touch",
        axes=(),
        is_train=lambda c: True,
        describe=lambda c: "move the index and thumb freely, touching each other",
        episode_steps=400,
        summary="free index-thumb motion with no object: pinches, rubbing, grazing, sustained contact",
        test_every=10,
        extra={"paper_episodes": 200},  # the paper's phase-1 data: 200 episodes x 400 steps
    ),
    "pencil": Task(
        name="pencil",
        axes=(
            Axis("diameter", (0.7, 0.9, 1.3, 1.4, 2.0), " mm", "pencil lead diameter"),
            Axis("angle", (-20, -10, 0, 10, 20), " deg", "pencil angle"),
        ),
        is_train=_pencil_train,
        describe=lambda c: f"insert a {c['diameter']} mm pencil lead into a pencil held at {_signed(c['angle'])} deg",
        episode_steps=200,
        summary="pencil lead insertion into a mechanical pencil (opening 3.0 mm)",
        extra={"opening_mm": 3.0},
    ),
    "coin": Task(
        name="coin",
        axes=(
            Axis("coin", ("1yen", "100yen", "500yen"), "", "coin denomination"),
            Axis("slot", ("left", "middle", "right"), "", "slot position"),
        ),
        is_train=lambda c: c["slot"] in ("left", "right"),
        describe=lambda c: f"insert a {c['coin'].replace('yen', ' yen')} coin into the {c['slot']} slot",
        episode_steps=200,
        summary="coin insertion into a 32 x 2 mm slot",
        extra={
            "coins_mm": {"1yen": (20.0, 1.5), "100yen": (22.6, 1.7), "500yen": (26.5, 1.8)},
            "slot_mm": (32.0, 2.0),
        },
    ),
    "clip": Task(
        name="clip",
        axes=(
            Axis("size", ("small", "big"), "", "paper clip size (small 28 mm, big 50 mm)"),
            Axis("position", ("front", "middle", "back"), "", "clip position along the paper edge"),
        ),
        is_train=lambda c: c["position"] in ("front", "back"),
        describe=lambda c: f"fix a {c['size']} paper clip onto the paper at the {c['position']}",
        episode_steps=200,
        summary="paper clip fixing onto a sheet of paper",
        extra={"clip_length_mm": {"small": 28.0, "big": 50.0}},
    ),
}


def task_of_string(task_string: str) -> tuple[Task, Condition] | None:
    """The catalogue task and condition whose task string is `task_string` (None when no task writes it).

    Every condition of every task has its own string (the string names the condition), so a dataset's frames
    alone say which task and condition each episode was recorded under (`tasa-dataset adopt` relies on it).
    """
    wanted = task_string.strip()
    for task in TASKS.values():
        for condition in task.conditions():
            if task.task_string(condition) == wanted:
                return task, condition
    return None


def get_task(name: str) -> Task:
    """A task of the catalogue by name; the error lists the known tasks."""
    try:
        return TASKS[name]
    except KeyError:
        raise UnknownConditionError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}") from None
