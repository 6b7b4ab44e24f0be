"""XELA uSkin fingertips, read from the XELA server's websocket stream.

- `protocol.py`: the server's 1.7/1.8 JSON frames parsed into tactile arrays (the wire format);
- `taxel_map.py`: which server sensor and taxels hold each fingertip of the hand profile;
- `config.py`: `XelaConfig` (server URL, fingertip map, limits) and the typed errors the driver raises;
- `driver.py`: `XelaStream`, the websocket client that keeps the latest baseline-subtracted sample;
- `fake.py`: `FakeXelaServer`, a XELA server on loopback with fault injection;
- `cli.py`: `tasa-xela`.

The driver modules never import the fake; the CLI and the rig's backend registry may.
"""

from tasa_data.drivers._lazy import lazy_exports

_EXPORTS = {
    "XelaStream": "driver",
    "TactileSample": "driver",
    "XelaConfig": "config",
    "XelaConnectionError": "config",
    "XelaBaselineError": "config",
    "XelaError": "taxel_map",
    "XelaConfigError": "taxel_map",
    "FingertipMap": "taxel_map",
    "XelaFrameError": "protocol",
}
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
