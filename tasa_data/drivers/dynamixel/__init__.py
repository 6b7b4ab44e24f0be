"""The Dynamixel leader: a passive Protocol 2.0 servo chain read through a ROBOTIS U2D2 (dynamixel-sdk).

- `protocol.py`: Protocol 2.0 packets, CRC and stuffing as pure functions (the wire format);
- `driver.py`: `DynamixelLeader`, the `leader-reader` sync-read loop behind a pyserial-like seam;
- `calibration.py`: the leader-to-follower joint mapping (`LeaderCalibration`);
- `fake.py`: `FakeDynamixelChain`, servos behind a fake serial object;
- `cli.py`: `tasa-calibrate`.

The driver modules never import the fake; the CLI and the rig's backend registry may.
"""

from tasa_data.drivers._lazy import lazy_exports

_EXPORTS = {
    "DynamixelLeader": "driver",
    "DynamixelLeaderConfig": "driver",
    "LeaderSample": "driver",
    "DynamixelConfigError": "driver",
    "LeaderNotFoundError": "driver",
    "LeaderDisconnectedError": "driver",
    "LeaderReadError": "driver",
    "DynamixelError": "protocol",
    "LeaderCalibration": "calibration",
    "LeaderCalibrationError": "calibration",
}
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
