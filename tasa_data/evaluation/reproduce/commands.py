"""The toolkit's own commands (tasa-sim, tasa-train) called in-process by the reproduction, as a user types them."""

from __future__ import annotations

import contextlib
import shlex
import sys
from collections.abc import Callable
from typing import Any, TextIO

Say = Callable[[str], None]


class ReproduceError(RuntimeError):
    """A step of the reproduction failed; the message says which command and why."""


def say(message: str) -> None:
    print(message, flush=True)


class ErrorLines:
    """stderr as it was, remembering the commands' `prog: error: ...` lines (the why of a failure)."""

    def __init__(self, target: TextIO) -> None:
        self.target = target
        self.error_lines: list[str] = []

    def write(self, text: str) -> int:
        self.target.write(text)
        self.error_lines += [ln.strip() for ln in text.splitlines() if ": error:" in ln]
        return len(text)

    def __getattr__(self, name: str) -> Any:  # flush, fileno, isatty...: the real stream's
        return getattr(self.target, name)


def run_command(prog: str, main: Callable[[list[str]], int], args: list[str], out: Say = say) -> None:
    """Print the command line, run `main(args)` here, raise ReproduceError naming the error line on failure."""
    out(f"$ {prog} {shlex.join(args)}")
    tee = ErrorLines(sys.stderr)
    with contextlib.redirect_stderr(tee):
        rc = main(args)
    if rc:
        why = tee.error_lines[-1] if tee.error_lines else "see the messages above"
        raise ReproduceError(f"`{prog}` exited {rc}: {why}")
