"""One simulated rig per process for the LeRobot plugins: the follower and the leader lease the same world.

Stock lerobot commands build the robot and the teleoperator separately. With `rig=sim` on both, they must
see one `SimRig`: the simulated operator moves the leader, and the follower is the simulated Allegro and
XELA of that same world. `lease(spec, profile_name)` starts the world on first use and counts the leases;
the last `release()` stops it. Worlds are keyed by everything that defines them (task, condition, preset,
seed, profile), so two devices configured alike share, and differently configured ones get their own.
"""

from __future__ import annotations

import atexit
import logging
import threading
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)


@dataclass
class SimRigSpec:
    """Which simulated world to run (`rig=sim`); give the robot and the teleop the same values to share it."""

    # Task of the simulated world: self_touch, or an object task (pencil, coin, clip).
    task: str = "self_touch"
    # Condition of an object task, e.g. {diameter: 0.7, angle: -20}; empty for self_touch.
    condition: dict[str, Any] = field(default_factory=dict)
    # Simulator preset: "default" (clean) or "hard" (noisier sensor, shakier operator).
    preset: str = "default"
    # Seed of the world (operator, sensor noise, object placement).
    seed: int = 0

    def key(self, profile_name: str) -> tuple:
        return (
            self.task,
            tuple(sorted((str(k), repr(v)) for k, v in self.condition.items())),
            self.preset,
            int(self.seed),
            profile_name,
        )


@dataclass
class _Entry:
    sim: Any
    leases: int = 0
    roles: set[str] = field(default_factory=set)


_lock = threading.Lock()
_worlds: dict[tuple, _Entry] = {}
_exit_hook_registered = False


class SimLease:
    """A hold on a shared `SimRig`; `release()` (idempotent) drops it and stops the world after the last one."""

    def __init__(self, key: tuple, sim: Any, role: str | None) -> None:
        self._key = key
        self.sim = sim
        self.role = role
        self._released = False

    def release(self) -> None:
        with _lock:
            if self._released:
                return
            self._released = True
            entry = _worlds.get(self._key)
            if entry is None:
                return
            entry.leases -= 1
            entry.roles.discard(self.role)
            if entry.leases > 0:
                return
            del _worlds[self._key]
        try:
            entry.sim.stop()
        except Exception:  # stopping a half-broken world must not mask the caller's own shutdown
            log.exception("stopping the simulated rig failed")
        log.info("simulated rig %s stopped", self._key)


def lease(spec: SimRigSpec, profile_name: str = "default", role: str | None = None) -> SimLease:
    """The running `SimRig` for this spec and profile, started on first use; release the lease when done.

    role: "leader" or "follower": a world has one of each (one fake servo chain, one virtual hand), so a
    second device of the same role on the same world is refused.
    """
    from tasa_data.hand import get_profile
    from tasa_data.sim.rig import SimRig

    key = spec.key(profile_name)
    with _lock:
        entry = _worlds.get(key)
        if entry is not None and role is not None and role in entry.roles:
            raise RuntimeError(
                f"the simulated rig {key} already has a {role} in this process: give this device another "
                "--*.sim.seed (its own world), or disconnect the other one first"
            )
        if entry is None:
            if _worlds:
                log.warning(
                    "a second simulated rig %s starts beside %s: the leader and the follower only share a world "
                    "when --robot.sim.* and --teleop.sim.* are equal",
                    key,
                    list(_worlds),
                )
            sim = SimRig(
                task=spec.task,
                condition=dict(spec.condition) or None,
                preset=spec.preset,
                seed=int(spec.seed),
                profile=get_profile(profile_name),
            )
            sim.start()
            _register_exit_hook()
            entry = _Entry(sim)
            _worlds[key] = entry
            log.info("simulated rig %s started", key)
        entry.leases += 1
        if role is not None:
            entry.roles.add(role)
        return SimLease(key, entry.sim, role)


def active_worlds() -> dict[tuple, int]:
    """Lease counts of the running shared worlds (for tests and diagnostics)."""
    with _lock:
        return {k: e.leases for k, e in _worlds.items()}


def _register_exit_hook() -> None:
    # Registered once, before any device's own exit hook (atexit runs last-in first-out): the devices
    # disconnect first, then whatever world is left is stopped while its threads still run.
    global _exit_hook_registered
    if not _exit_hook_registered:
        atexit.register(_stop_all)
        _exit_hook_registered = True


def _stop_all() -> None:
    with _lock:
        entries = list(_worlds.items())
        _worlds.clear()
    for key, entry in entries:
        log.warning("simulated rig %s still running at exit (%d leases): stopping it", key, entry.leases)
        try:
            entry.sim.stop()
        except Exception:
            log.exception("stopping the simulated rig failed")
