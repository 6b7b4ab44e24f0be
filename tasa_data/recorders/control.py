"""Episode control: what the person at the rig (or a script) says between and during episodes.

Commands: `start` an episode, `stop` it early and save what was recorded, `discard` it and re-record,
`quit` the session; after an episode, its outcome (`success` / `failure` / `unlabelled`) when outcomes
are being labelled. `HeadlessControl` drives fixed-length episodes for scripts and tests;
`KeyboardControl` reads single keys from the terminal on a `keyboard` thread.
"""

from __future__ import annotations

import contextlib
import os
import queue
import select
import sys
import threading
from collections.abc import Callable
from typing import Any, Protocol

START, STOP, DISCARD, QUIT = "start", "stop", "discard", "quit"
KEYS = {
    " ": START,
    "\r": START,
    "\n": START,
    "s": STOP,
    "d": DISCARD,
    "q": QUIT,
    "y": "success",
    "n": "failure",
    "u": "unlabelled",
}
HELP = "keys: [space/enter] start  [s] stop & save  [d] discard & re-record  [q] quit  |  outcome: [y] [n] [u]"


class EpisodeControl(Protocol):
    def wait_start(self, episode: int, total: int) -> str:
        """Block until the next episode should start; returns START or QUIT."""
        ...

    def poll(self) -> str | None:
        """A command given during the episode (STOP, DISCARD, QUIT) or None; never blocks."""
        ...

    def ask_outcome(self, episode: int, suggestion: str | None) -> str:
        """The episode's outcome: success, failure or unlabelled."""
        ...

    def notify(self, message: str) -> None:
        """Tell the person something (why an episode stopped, what to do next)."""
        ...


class HeadlessControl:
    """Fixed-length episodes, one after the other; `script` (episode -> command at a tick) drives tests.

    pause_s: wait between episodes (time to reset objects). outcome: what ask_outcome answers; `auto`
    takes the simulator's suggestion when there is one.
    """

    def __init__(
        self,
        pause_s: float = 0.0,
        outcome: str = "auto",
        script: Callable[[int, int], str | None] | None = None,
        printer: Callable[[str], None] | None = None,
    ) -> None:
        self.pause_s = float(pause_s)
        self.outcome = outcome
        self.script = script
        self.printer = printer or (lambda m: print(m, file=sys.stderr, flush=True))
        self._stop = threading.Event()
        self.episode = 0
        self.tick = 0
        self.messages: list[str] = []

    def wait_start(self, episode: int, total: int) -> str:
        self.episode = episode
        self.tick = 0
        if self.pause_s > 0 and episode > 0 and self._stop.wait(self.pause_s):
            return QUIT
        return QUIT if self._stop.is_set() else START

    def poll(self) -> str | None:
        if self._stop.is_set():
            return QUIT
        if self.script is not None:
            return self.script(self.episode, self.tick)
        return None

    def set_tick(self, tick: int) -> None:
        self.tick = tick

    def ask_outcome(self, episode: int, suggestion: str | None) -> str:
        if self.outcome == "auto":
            return suggestion or "unlabelled"
        return self.outcome

    def notify(self, message: str) -> None:
        self.messages.append(message)
        self.printer(message)

    def request_quit(self) -> None:
        self._stop.set()


class KeyboardControl:
    """Single-key commands from a terminal (cbreak mode, restored on close) read on the `keyboard` thread."""

    def __init__(self, stream=None, printer: Callable[[str], None] | None = None) -> None:
        self.stream = stream or sys.stdin
        self.printer = printer or (lambda m: print(m, file=sys.stderr, flush=True))
        self._keys: queue.Queue[str] = queue.Queue()
        self._stop = threading.Event()
        self._saved_attrs: list[Any] | None = None  # the terminal settings to restore
        self._thread: threading.Thread | None = None

    def start(self) -> KeyboardControl:
        fd = self.stream.fileno()
        if os.isatty(fd):
            import termios
            import tty

            self._saved_attrs = termios.tcgetattr(fd)
            tty.setcbreak(fd)
        self._thread = threading.Thread(target=self._run, name="keyboard", daemon=True)
        self._thread.start()
        self.printer(HELP)
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._saved_attrs is not None:
            import termios

            with contextlib.suppress(Exception):
                termios.tcsetattr(self.stream.fileno(), termios.TCSADRAIN, self._saved_attrs)
            self._saved_attrs = None

    def __enter__(self) -> KeyboardControl:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        fd = self.stream.fileno()
        while not self._stop.is_set():
            ready, _, _ = select.select([fd], [], [], 0.1)
            if not ready:
                continue
            ch = os.read(fd, 1).decode(errors="ignore").lower()
            if not ch:  # end of input: treat as quit
                self._keys.put(QUIT)
                return
            cmd = KEYS.get(ch)
            if cmd is not None:
                self._keys.put(cmd)

    def _next(self, wanted: set[str], timeout: float | None = None) -> str | None:
        while True:
            try:
                cmd = self._keys.get(timeout=timeout)
            except queue.Empty:
                return None
            if cmd in wanted:
                return cmd

    def wait_start(self, episode: int, total: int) -> str:
        self.printer(f"episode {episode + 1}/{total}: fingers free, then press space to start (q quits)")
        return self._next({START, QUIT}) or QUIT

    def poll(self) -> str | None:
        try:
            cmd = self._keys.get_nowait()
        except queue.Empty:
            return None
        return cmd if cmd in (STOP, DISCARD, QUIT) else None

    def ask_outcome(self, episode: int, suggestion: str | None) -> str:
        hint = f" (simulator says {suggestion})" if suggestion else ""
        self.printer(f"episode {episode + 1} outcome{hint}: [y] success  [n] failure  [u] unlabelled")
        return self._next({"success", "failure", "unlabelled"}) or "unlabelled"

    def notify(self, message: str) -> None:
        self.printer(message)
