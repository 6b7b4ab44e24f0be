"""What a backend gets while one rig is built: the `RigContext` it shares, the `Factory` signature, `RigError`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from tasa_data.hand import HandProfile


class RigError(RuntimeError):
    """The rig could not be built or started; the message names the device and what to check."""


@dataclass
class RigContext:
    """What the backends share while building one rig: the profile, the task, resources to clean up."""

    profile: HandProfile
    task: str
    condition: dict[str, Any]
    seed: int
    preset: str
    sim: Any = None  # the SimRig, when a device uses the sim backend
    fakes: dict[str, Any] = field(default_factory=dict)
    # RigConfig.reader_isolation: "process" puts the leader and XELA readers (and their fakes) in processes of
    # their own, and the simulated world with its devices in a sim-world process; "thread" keeps them all here.
    reader_isolation: str = "process"
    cleanup: list[Callable[[], None]] = field(default_factory=list)

    def get_sim(self) -> Any:
        """The simulated world every `sim` device of this rig shares, started on first use."""
        if self.sim is None:
            SimRig = simrig_class()
            if SimRig is None:
                raise RigError(
                    "the sim backend needs tasa_data.sim.rig.SimRig, which is not importable: use --rig fake"
                )
            sim: Any
            kwargs: dict[str, Any] = {
                "task": self.task,
                "condition": self.condition,
                "preset": self.preset,
                "seed": self.seed,
            }
            if self.reader_isolation == "process":
                # The world and its simulated devices in a sim-world process of their own (tasa_data/sim/host.py).
                from tasa_data.sim.host import SimRigProcess

                sim = SimRigProcess(**kwargs, profile=self.profile)
            else:  # "thread": the world's threads in this process, as before (debugging)
                sim = SimRig(**kwargs, profile=self.profile)
            sim.start()
            self.sim = sim
            self.cleanup.append(sim.stop)
        return self.sim


def simrig_class() -> Any:
    """The simulated world's `SimRig` class, or None when the simulator is not installed."""
    for module in ("tasa_data.sim", "tasa_data.sim.rig"):
        try:
            mod = __import__(module, fromlist=["SimRig"])
        except ImportError:
            continue
        if hasattr(mod, "SimRig"):
            return mod.SimRig
    return None


# A backend: factory(context, driver_config) returns the device's driver, not yet connected.
Factory = Callable[[RigContext, Any], Any]
