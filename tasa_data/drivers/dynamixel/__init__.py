"""The Dynamixel leader: a passive Protocol 2.0 servo chain read through a ROBOTIS U2D2 (dynamixel-sdk).

- `protocol.py`: Protocol 2.0 packets, CRC and stuffing as pure functions (the wire format);
- `config.py`: `DynamixelLeaderConfig` and the typed errors the driver raises;
- `port.py`: the transport seam, the SDK's PortHandler on a real port or a pyserial-like object (`SerialLike`);
- `driver.py`: `DynamixelLeader`, the `leader-reader` sync-read loop;
- `calibration.py`: the leader-to-follower joint mapping (`LeaderCalibration`);
- `fake.py`: `FakeDynamixelChain`, servos behind a fake serial object;
- `cli.py`: `tasa-calibrate`.

The driver modules never import the fake; the CLI and the rig's backend registry may.
"""

from tasa_data.drivers._lazy import lazy_exports

_EXPORTS = {
    "DynamixelLeader": "driver",
    "LeaderSample": "driver",
    "DynamixelLeaderConfig": "config",
    "DynamixelConfigError": "config",
    "LeaderNotFoundError": "config",
    "LeaderDisconnectedError": "config",
    "LeaderReadError": "config",
    "SerialLike": "port",
    "DynamixelError": "protocol",
    "LeaderCalibration": "calibration",
    "LeaderCalibrationError": "calibration",
}
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
