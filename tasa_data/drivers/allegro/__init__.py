"""The left Allegro Hand V4 over CAN (python-can), one file per job.

- `protocol.py`: the V4 CAN frames as pure encoders and decoders (the wire format);
- `config.py`: `AllegroConfig` (bus, gains, filter, safety limits) and the typed errors the driver raises;
- `driver.py`: `AllegroHand`, the host-side PD loop at 333 Hz with its safety checks;
- `process.py`: the same loop in a process of its own (`make_allegro_hand` picks the isolation);
- `shm.py`: the shared-memory block between that process and its caller (numpy only);
- `fake.py`: `SimulatedAllegro`, a V4 hand on a python-can bus; `can_link.py`: the `tasa_link`
  interface that carries its frames between processes;
- `cli.py`: `tasa-allegro`.

The driver modules never import the fake; the CLI and the rig's backend registry may.
"""

from tasa_data.drivers._lazy import lazy_exports

_EXPORTS = {
    "AllegroHand": "driver",
    "AllegroState": "driver",
    "AllegroConfig": "config",
    "AllegroConfigError": "config",
    "AllegroConnectError": "config",
    "AllegroWatchdogError": "config",
    "AllegroBusError": "config",
    "AllegroTargetError": "config",
    "AllegroError": "protocol",
    "AllegroFrameError": "protocol",
    "UnsupportedHardwareError": "protocol",
    "AllegroHandProcess": "process",
    "make_allegro_hand": "process",
}
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
