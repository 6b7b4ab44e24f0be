"""XELA server frames (1.7/1.8 websocket JSON) parsed into fingertip tactile arrays: a pure function.

`parse_frame(text, fingertip_map, profile)` turns one websocket message into an `XelaFrame` (the
server's frame counter and time, raw counts (tips, taxels, 3) for the profile's fingertips), returns
None for a control message such as `{"message": "Welcome"}`, or raises `XelaFrameError` whose
`reason` is one of `REJECT_REASONS`. Nothing here does I/O, so the parser is fuzzed on its own.

Per sensor the values come from `integer` (a list of counts) or, failing that, from `data` (comma-
separated 4-digit hex); `calibrated` (newtons) only when asked for and present in every mapped sensor.
Per taxel the order is x, y, z.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from operator import itemgetter
from typing import Any

import numpy as np
import numpy.typing as npt

from tasa_data.drivers.xela.taxel_map import FingertipMap, XelaError, resolve_fingertip_map
from tasa_data.hand import AXES, DEFAULT_PROFILE, HandProfile

# Raw XELA counts are unsigned 16-bit.
COUNT_MAX = 0xFFFF
# Bounds one message (bytes); a full single-sensor Allegro frame with every optional field is far smaller.
DEFAULT_MAX_MESSAGE_BYTES = 512 * 1024
# The TaSA lab's client: a frame whose values are half or more <= 1 is a sensor dropout.
DEFAULT_DROPOUT_LEVEL = 1.0
DEFAULT_DROPOUT_FRACTION = 0.5

SOURCES: tuple[str, ...] = ("integer", "data", "calibrated")

# Every reason a frame can be rejected for (health() counts rejections under these names).
REJECT_REASONS: tuple[str, ...] = (
    "too_large",  # message longer than max_message_bytes
    "not_json",  # not valid JSON text (or not UTF-8)
    "not_object",  # JSON, but not an object
    "bad_counter",  # "message" missing, or not a non-negative integer (nor a control string)
    "missing_sensor",  # a sensor the fingertip map reads is absent or not an object
    "bad_sensor",  # the sensor object lacks values or has a bad "taxels" field
    "wrong_count",  # value count is not 3 x taxels, or the map asks for a taxel the sensor lacks
    "bad_values",  # values are not numbers (integer list) or not 4-digit hex (data string)
    "out_of_range",  # counts outside 0..65535, or non-finite values
    "dropout",  # half or more of a fingertip's counts <= 1: the sensor dropped out
)

# Values per taxel on the wire: x, y, z.
_N_AXES = len(AXES)
_FLOAT32_MAX = float(np.finfo(np.float32).max)
_HEX_LIST = re.compile(r"[0-9A-Fa-f]{1,4}(?:,[0-9A-Fa-f]{1,4})*")


class XelaFrameError(XelaError):
    """One XELA frame was rejected; `reason` is one of REJECT_REASONS, `counter` the frame's if known."""

    def __init__(self, reason: str, detail: str, counter: int | None = None) -> None:
        super().__init__(detail)
        self.reason = reason
        self.counter = counter


@dataclass(frozen=True, slots=True)
class XelaFrame:
    """One parsed data frame: counter, server time (NaN if absent), raw values (tips, taxels, 3) float32."""

    counter: int
    server_time: float
    raw: npt.NDArray[np.float32]
    source: str


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _hex_values(text: Any, key: str, counter: int) -> npt.NDArray[np.integer[Any]]:
    if not isinstance(text, str):
        raise XelaFrameError("bad_values", f'sensor "{key}" field "data" is not a string', counter)
    n = text.count(",") + 1
    # Fast path: fixed 4-digit tokens, commas exactly every fifth character.
    if len(text) == 5 * n - 1 and text[4::5] == "," * (n - 1):
        try:
            packed = bytes.fromhex(text.replace(",", ""))
        except ValueError:
            packed = b""
        if len(packed) == 2 * n:
            return np.frombuffer(packed, dtype=">u2")
    if not _HEX_LIST.fullmatch(text):
        raise XelaFrameError("bad_values", f'sensor "{key}" field "data" is not comma-separated hex', counter)
    return np.fromiter((int(tok, 16) for tok in text.split(",")), dtype=np.int64, count=n)


def _number_values(values: Any, key: str, field: str, counter: int) -> npt.NDArray[Any]:
    arr: npt.NDArray[Any] | None
    try:
        arr = np.asarray(values)
    except (ValueError, TypeError, OverflowError):
        arr = None
    # Booleans, strings, nested lists and huge integers all land outside the numeric kinds.
    if arr is None or arr.ndim != 1 or arr.dtype.kind not in "iuf":
        raise XelaFrameError("bad_values", f'sensor "{key}" field "{field}" is not a flat list of numbers', counter)
    return arr


def _sensor_values(
    sensor: Any, key: str, counter: int, calibrated: bool, picks: tuple[int, ...] | None, top: int = -1
) -> tuple[npt.NDArray[np.float32], int, str]:
    """(float32 values at `picks` (flat value indices, `top` the largest; None: all), taxel count, source field)."""
    if not isinstance(sensor, dict):
        raise XelaFrameError(
            "missing_sensor", f'sensor "{key}" is missing from the frame: check the fingertip map', counter
        )
    n_taxels = sensor.get("taxels")
    if n_taxels is not None and (not _is_int(n_taxels) or n_taxels <= 0):
        raise XelaFrameError("bad_sensor", f'sensor "{key}" has taxels={n_taxels!r}', counter)
    hex_values = None
    if calibrated and "calibrated" in sensor:
        source, values = "calibrated", sensor["calibrated"]
    elif "integer" in sensor:
        source, values = "integer", sensor["integer"]
    elif "data" in sensor:
        source, values = "data", None
        hex_values = _hex_values(sensor["data"], key, counter)
    else:
        raise XelaFrameError("bad_sensor", f'sensor "{key}" has neither "integer" nor "data" values', counter)
    if hex_values is None and not isinstance(values, list):
        raise XelaFrameError("bad_values", f'sensor "{key}" field "{source}" is not a list', counter)
    n_values = len(values) if hex_values is None else hex_values.size
    if n_taxels is None:
        n_taxels = n_values // _N_AXES
    if n_values != _N_AXES * n_taxels or n_values == 0:
        raise XelaFrameError(
            "wrong_count",
            f'sent {n_values} values for sensor "{key}" (expected {_N_AXES * n_taxels} for {n_taxels} taxels)',
            counter,
        )
    if picks is not None and top >= n_values:
        raise XelaFrameError(
            "wrong_count",
            f'sensor "{key}" has {n_taxels} taxels but the fingertip map reads taxel {top // _N_AXES}:'
            " check the fingertip map",
            counter,
        )
    # Only the values the map reads are converted and checked: most of a single-sensor hand is not a fingertip.
    if hex_values is not None:
        return (hex_values if picks is None else hex_values[list(picks)]).astype(np.float32), n_taxels, source
    arr = _number_values(values if picks is None else itemgetter(*picks)(values), key, source, counter)
    if source == "calibrated":
        if not np.abs(arr).max() <= _FLOAT32_MAX:  # NaN fails the comparison too
            raise XelaFrameError("out_of_range", f'sensor "{key}" calibrated values are not finite', counter)
    else:
        # Bound-check before the float32 cast could hide anything (inf, NaN, >65535, negatives).
        lo, hi = arr.min(), arr.max()
        if not (math.isfinite(lo) and math.isfinite(hi) and lo >= 0 and hi <= COUNT_MAX):
            raise XelaFrameError("out_of_range", f'sensor "{key}" counts outside 0..{COUNT_MAX}', counter)
        if arr.dtype.kind == "f" and not np.array_equal(arr, np.floor(arr)):
            raise XelaFrameError("bad_values", f'sensor "{key}" counts are not whole numbers', counter)
    return arr.astype(np.float32), n_taxels, source


def decode_sensor(
    sensor: Any, key: str, counter: int = -1, calibrated: bool = False
) -> tuple[npt.NDArray[np.float32], str]:
    """All taxels of one sensor object as float32 (taxels, 3) and the field they came from.

    Raises XelaFrameError for a sensor the parser must reject (see REJECT_REASONS).
    """
    values, n_taxels, source = _sensor_values(sensor, key, counter, calibrated, None)
    return values.reshape(n_taxels, _N_AXES), source


def parse_frame(
    message: str | bytes,
    fingertip_map: FingertipMap | str | dict[str, Any],
    profile: HandProfile = DEFAULT_PROFILE,
    *,
    use_calibrated: bool = False,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    dropout_level: float = DEFAULT_DROPOUT_LEVEL,
    dropout_fraction: float = DEFAULT_DROPOUT_FRACTION,
) -> XelaFrame | None:
    """Parse one XELA message: an XelaFrame, None for a control message, or XelaFrameError(reason).

    The dropout rule applies to counts per fingertip (not to calibrated newtons, which rest near 0).
    """
    fmap = fingertip_map if isinstance(fingertip_map, FingertipMap) else resolve_fingertip_map(fingertip_map, profile)
    if not isinstance(message, str | bytes | bytearray):
        raise XelaFrameError("not_json", f"message is {type(message).__name__}, not text")
    if len(message) > max_message_bytes:
        raise XelaFrameError(
            "too_large", f"message of {len(message)} bytes exceeds max_message_bytes={max_message_bytes}"
        )
    try:
        doc = json.loads(message)
    except (ValueError, RecursionError):  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise XelaFrameError("not_json", "message is not valid JSON") from None
    if not isinstance(doc, dict):
        raise XelaFrameError("not_object", f"message is a JSON {type(doc).__name__}, not an object")
    counter = doc.get("message")
    if isinstance(counter, str):
        return None  # control message ({"message": "Welcome"})
    if not isinstance(counter, int) or isinstance(counter, bool) or counter < 0:
        raise XelaFrameError("bad_counter", f'frame counter "message" is {counter!r}, not a non-negative integer')
    t = doc.get("time")
    server_time = float(t) if isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t) else math.nan

    sensors = fmap.sensors
    calibrated = use_calibrated and all(isinstance(doc.get(k), dict) and "calibrated" in doc[k] for k in sensors)
    n_tips, n_taxels, n_axes = profile.tactile_shape
    parts = []
    source = ""
    for key in sensors:
        values, _, source = _sensor_values(
            doc.get(key), key, counter, calibrated, fmap.value_picks(key), fmap.max_value_pick(key)
        )
        parts.append(values)
    # Values arrive grouped by sensor; the map knows the order that puts the tips back in profile order.
    grouped: npt.NDArray[np.float32] = (parts[0] if len(parts) == 1 else np.concatenate(parts)).reshape(
        n_tips, n_taxels * n_axes
    )
    if fmap.profile_order is not None:
        grouped = grouped[fmap.profile_order]
    if source != "calibrated":
        low = np.count_nonzero(grouped <= dropout_level, axis=1)
        if low.max() >= dropout_fraction * n_taxels * n_axes:
            tip = int(np.argmax(low))
            raise XelaFrameError(
                "dropout",
                f'{fmap.tips[tip]} (sensor "{fmap.sources[tip].sensor}") reads {low[tip]} of'
                f" {n_taxels * n_axes} values <= {dropout_level:g}: sensor dropout",
                counter,
            )
    raw = grouped.reshape(n_tips, n_taxels, n_axes)
    return XelaFrame(counter=counter, server_time=server_time, raw=raw, source=source)
