"""Completion markers: a long run resumes where it stopped, redoing only the parts that did not finish.

A part (a dataset generated, a training run, one policy's trials) writes its marker after its outputs, as
`<folder>/<part with / as -->.json`, atomically (temporary file, fsync, rename). A part counts as complete
when its marker is there, was written by a run of the same sizes, and every output it names still exists;
otherwise it is done again. `make demo` (tasa_data/demo.py) and `tasa-eval reproduce` share this.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path


def claim_folder(path: Path, sizes: dict) -> dict | None:
    """Make `path` (a run's plan.json) record `sizes`: None when it did or now does, else the other sizes it
    holds (an output folder holds one run; mixing sizes there would make the markers redo everything)."""
    if path.exists():
        try:
            before = json.loads(path.read_text(encoding="utf-8"))
        except ValueError:
            before = None  # unreadable: taken as this run's (its markers are checked one by one anyway)
        return before if before is not None and before != sizes else None
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(sizes) + "\n", encoding="utf-8")
    return None


class IncompletePartError(RuntimeError):
    """A part that had to be complete already (check-only mode) is not."""


class Markers:
    """The completion markers of one run: `folder` holds them, `sizes` is what makes two runs the same run."""

    def __init__(self, folder: Path, sizes: dict, say: Callable[[str], None] = print) -> None:
        self.folder = Path(folder)
        self.sizes = sizes
        self.say = say
        # While set, a part that is not complete raises IncompletePartError instead of running.
        self.check_only = False

    def path(self, part: str) -> Path:
        return self.folder / (part.replace("/", "--") + ".json")

    def read(self, part: str) -> dict | None:
        try:
            doc = json.loads(self.path(part).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        return doc if isinstance(doc, dict) else None

    def complete(self, part: str, outputs: list[Path]) -> bool:
        """The part finished before in a run of the same sizes, and its outputs are all still there."""
        m = self.read(part)
        return m is not None and m.get("sizes") == self.sizes and all(Path(p).exists() for p in outputs)

    def mark(self, part: str, outputs: list[Path], **extra) -> None:
        """Write the part's marker atomically, after its outputs; `extra` (e.g. wall_s) is stored with it."""
        path = self.path(part)
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {
            "part": part,
            "sizes": self.sizes,
            "outputs": [str(p) for p in outputs],
            "finished_at": time.time(),
            **extra,
        }
        tmp = path.with_suffix(".tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(json.dumps(doc, indent=1, default=str) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def forget(self, part: str) -> None:
        self.path(part).unlink(missing_ok=True)

    @contextlib.contextmanager
    def part(self, part: str, outputs: list[Path]) -> Iterator[bool]:
        """`with markers.part(...) as todo: if todo: ...`: todo is False (and a line says so) when the part is
        complete; otherwise the body runs and the marker (with the body's wall time) is written once it returns."""
        if self.complete(part, outputs):
            self.say(f"  {part}: complete, skipped")
            yield False
            return
        if self.check_only:
            raise IncompletePartError(f"{part} is not complete: resume without --from to do it first")
        self.forget(part)
        t0 = time.monotonic()
        yield True
        self.mark(part, outputs, wall_s=time.monotonic() - t0)
