"""`tasa-sim view`: one simulated episode in MuJoCo's passive viewer, at the speed of the wall clock.

The world, the operator (self-touch) and the expert (object tasks) are the generator's (`generate.py`), so what
the window shows is what `tasa-sim generate` records for that seed and condition. The viewer only reads the
world's MuJoCo data between steps (`sync`); a closed window ends the episode early.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol

from tasa_data.sim.world import World


class NoDisplayError(RuntimeError):
    """MuJoCo's viewer needs a window system and none is reachable from this process."""


class PassiveViewer(Protocol):
    """What `run_view` needs of `mujoco.viewer.launch_passive`'s handle."""

    def is_running(self) -> bool: ...
    def sync(self) -> None: ...
    def close(self) -> None: ...


def display_problem(env: Mapping[str, str] | None = None, platform: str | None = None) -> str:
    """Why no viewer window can open here ('' when one can): a Linux host with neither X11 nor Wayland."""
    found: Mapping[str, str] = os.environ if env is None else env
    platform = sys.platform if platform is None else platform
    if platform.startswith("linux") and not (found.get("DISPLAY") or found.get("WAYLAND_DISPLAY")):
        return (
            "no display: neither DISPLAY nor WAYLAND_DISPLAY is set, so MuJoCo's viewer cannot open a window. "
            "Run it on a desktop session, or over `ssh -X`; without a window, `tasa-sim preview` prints the "
            "episodes' contact and success figures and `tasa-dataset view` shows a recorded dataset in Rerun"
        )
    return ""


def launch(world: World) -> PassiveViewer:
    """MuJoCo's passive viewer on the world's first episode; NoDisplayError says why when no window opens."""
    problem = display_problem()
    if problem:
        raise NoDisplayError(problem)
    import mujoco.viewer

    w = world.worlds[0]
    try:
        return mujoco.viewer.launch_passive(w.model, w.data)
    except RuntimeError as e:  # macOS outside `mjpython`, or a display that refused the GL context
        hint = " (on macOS run it as `mjpython -m tasa_data.sim.cli view ...`)" if sys.platform == "darwin" else ""
        raise NoDisplayError(f"MuJoCo's viewer did not open: {e}{hint}") from None


def run_view(
    world: World,
    command: Callable[[World, float], tuple[Any, Any]],
    duration_s: float,
    viewer: PassiveViewer,
    speed: float = 1.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> int:
    """Step the world for duration_s with the command function's executed targets, showing each command period.

    speed scales the wall clock (0: as fast as the host steps). Returns the viewer syncs done; stops early when
    the window is closed."""
    p = world.preset
    per_cmd = max(1, round(1.0 / (p.command_hz * p.dt_s)))
    periods = max(1, round(duration_s * p.command_hz))
    start = clock()
    syncs = 0
    for k in range(periods):
        if not viewer.is_running():
            break
        executed, _label = command(world, world.t)
        world.step(world.profile.clip_to_limits(executed), world_steps=per_cmd)
        viewer.sync()
        syncs += 1
        if speed > 0:
            ahead = (k + 1) / p.command_hz / speed - (clock() - start)
            if ahead > 0:
                sleep(ahead)
    return syncs
