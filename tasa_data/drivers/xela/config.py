"""What the XELA stream is configured with, and the typed errors its driver raises.

`XelaConfig.validate(profile)` checks every field before anything connects (`XelaConfigError`) and
resolves the fingertip map (`taxel_map.py`). The driver raises `XelaConnectionError` when no usable frame
arrives at connect and `XelaBaselineError` when a baseline cannot be captured or set; a rejected frame is
never an exception to the caller (it is counted by reason, see `protocol.REJECT_REASONS`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from websockets.exceptions import InvalidURI
from websockets.uri import parse_uri

from tasa_data.drivers.errors import DeviceNotFoundError
from tasa_data.drivers.xela.protocol import (
    DEFAULT_DROPOUT_FRACTION,
    DEFAULT_DROPOUT_LEVEL,
    DEFAULT_MAX_MESSAGE_BYTES,
)
from tasa_data.drivers.xela.taxel_map import PER_TIP, FingertipMap, XelaConfigError, XelaError, resolve_fingertip_map
from tasa_data.hand import DEFAULT_PROFILE, HandProfile

__all__ = [
    "CONNECTION_LIMIT_FACTOR",
    "XelaBaselineError",
    "XelaConfig",
    "XelaConfigError",
    "XelaConnectionError",
    "XelaError",
]

# A message over max_message_bytes is read and skipped; one over this many times it ends the connection
# (websockets refuses it before it is in memory, closing with 1009), which then reopens after reconnect_min_s.
CONNECTION_LIMIT_FACTOR = 8


class XelaConnectionError(XelaError, DeviceNotFoundError):
    """The XELA server is not reachable or sends no usable frames."""


class XelaBaselineError(XelaError):
    """A baseline could not be captured or set (no frames, wrong shape)."""


@dataclass
class XelaConfig:
    """How to reach XELA's server and how to read its frames for the hand profile's fingertips."""

    # The XELA server's websocket (xela_server's port, 5000 by default; some installations use the LAN address).
    url: str = "ws://127.0.0.1:5000"
    # A preset of taxel_map.PRESETS, or {tip name: {sensor: key, taxels: [indices]}}; see docs/hardware.md.
    fingertip_map: str | dict[str, Any] = PER_TIP
    # Seconds of frames averaged by capture_baseline() (fingers free).
    baseline_s: float = 2.0
    # A sample older than this is stale (health()["stale"]); the recorder decides what to do with it.
    stale_after_s: float = 0.2
    # Reconnect backoff: first wait, doubled after each failed attempt up to the maximum.
    reconnect_min_s: float = 0.1
    reconnect_max_s: float = 2.0
    # connect() waits this long for the first valid frame before raising XelaConnectionError.
    connect_timeout_s: float = 5.0
    # Use the server's "calibrated" values (newtons) when every mapped sensor carries them.
    use_calibrated: bool = False
    # Largest websocket message parsed (bytes): a larger one is skipped and counted (rejected "too_large"), the
    # connection kept; one over CONNECTION_LIMIT_FACTOR (8) times this ends the connection (memory safety).
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    # Dropout rule (the TaSA lab's): reject a frame when this fraction of a tip's counts are <= the level.
    dropout_level: float = DEFAULT_DROPOUT_LEVEL
    dropout_fraction: float = DEFAULT_DROPOUT_FRACTION
    # Websocket keepalive pings (s); 0 disables them (for a server that does not answer pings).
    ping_interval_s: float = 20.0

    def validate(self, profile: HandProfile = DEFAULT_PROFILE) -> FingertipMap:
        """Check every field (raises XelaConfigError naming it) and return the resolved fingertip map."""
        try:
            parse_uri(self.url)
        except InvalidURI:
            raise XelaConfigError(
                f"XELA url {self.url!r} is not a ws:// or wss:// URL, e.g. ws://127.0.0.1:5000"
            ) from None
        positive = {
            "baseline_s": self.baseline_s,
            "stale_after_s": self.stale_after_s,
            "reconnect_min_s": self.reconnect_min_s,
            "reconnect_max_s": self.reconnect_max_s,
            "connect_timeout_s": self.connect_timeout_s,
            "max_message_bytes": self.max_message_bytes,
        }
        for name, value in positive.items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise XelaConfigError(f"XELA config {name}={value!r} must be a positive number")
        if self.reconnect_max_s < self.reconnect_min_s:
            raise XelaConfigError(
                f"XELA config reconnect_max_s={self.reconnect_max_s} is below reconnect_min_s={self.reconnect_min_s}"
            )
        if not 0 < self.dropout_fraction <= 1:
            raise XelaConfigError(f"XELA config dropout_fraction={self.dropout_fraction} must be in (0, 1]")
        if self.ping_interval_s < 0:
            raise XelaConfigError(f"XELA config ping_interval_s={self.ping_interval_s} must be >= 0 (0: off)")
        return resolve_fingertip_map(self.fingertip_map, profile)
