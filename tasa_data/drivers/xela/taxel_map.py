"""XELA fingertip maps: which sensor and which taxels of it hold each fingertip of the hand profile.

The XELA server numbers its sensors "1".."N" and each sensor's taxels 0..n-1; the hand profile names
fingertips (`index_tip`, `thumb_tip`, ...). A fingertip map joins the two: for every profile fingertip
a sensor key and the list of its taxel indices inside that sensor, in the profile's taxel order.

Presets (configuration, not code paths; write an explicit map when a rig differs):
- "per_tip": one sensor per fingertip, keys "1".."N" in profile tip order, taxels 0..n-1.
- "allegro_set": the whole XELA Allegro set arrives as ONE sensor "1" (4 fingertips, 11 finger pads,
  3 palm pads). The flat order is not public, so this preset is an ASSUMPTION, checked with
  `tasa-xela` by pressing each tip: the set is taken as contiguous groups, thumb first
  (tip + 2 pads: flat taxels 0..61, the tip being the first block), then index, middle and ring
  (tip + 3 pads each, tip first), then the 3 palm pads. `allegro_set_map(...)` takes the group order
  and the tip's place in its group as arguments, for the two most likely alternatives.
"""

from __future__ import annotations

import ast
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from tasa_data.drivers.errors import DriverConfigError, DriverError
from tasa_data.hand import ALLEGRO_FINGERS, AXES, DEFAULT_PROFILE, HandProfile

# The preset names (the second names the whole XELA Allegro set, `allegro_set_total_taxels` taxels as one sensor).
PER_TIP, ALLEGRO_SET = "per_tip", "allegro_set"
PRESETS: tuple[str, ...] = (PER_TIP, ALLEGRO_SET)

# The XELA Allegro set's modules (uSkin product data): a finger pad is a 4 x 4 flat module, a palm pad
# a 4 x 6 flat module; fingertips come from the hand profile.
PAD_TAXELS = 4 * 4
PALM_PAD_TAXELS = 4 * 6
PALM_PADS = 3
# Pads per finger below the tip: the thumb has one joint segment fewer covered.
PADS_PER_FINGER: dict[str, int] = {"thumb": 2, "index": 3, "middle": 3, "ring": 3}
# Assumed flat group order of the single-sensor set (the thumb group is known to come first).
ALLEGRO_SET_GROUP_ORDER: tuple[str, ...] = ("thumb", "index", "middle", "ring")


class XelaError(DriverError):
    """Something about the XELA tactile stream is wrong; the message says what to check."""


class XelaConfigError(XelaError, DriverConfigError):
    """The XELA configuration (URL, fingertip map, limits) is wrong; raised before connecting."""


@dataclass(frozen=True)
class TipSource:
    """Where one fingertip's taxels live: a sensor key and the taxel indices in profile taxel order."""

    sensor: str
    taxels: tuple[int, ...]


@dataclass(frozen=True)
class FingertipMap:
    """A validated map for one hand profile: one `TipSource` per profile fingertip, in profile order."""

    tips: tuple[str, ...]
    sources: tuple[TipSource, ...]
    # Cached per-sensor gathers, derived in __post_init__: the parser touches each sensor once however many
    # tips it holds.
    _by_sensor: dict[str, tuple[int, ...]] = field(init=False, repr=False, compare=False)
    _index_arrays: tuple[npt.NDArray[np.intp], ...] = field(init=False, repr=False, compare=False)
    _picks: dict[str, tuple[int, ...]] = field(init=False, repr=False, compare=False)
    _max_pick: dict[str, int] = field(init=False, repr=False, compare=False)
    _profile_order: npt.NDArray[np.intp] | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_sensor: dict[str, list[int]] = {}
        for i, src in enumerate(self.sources):
            by_sensor.setdefault(src.sensor, []).append(i)
        groups = {k: tuple(v) for k, v in by_sensor.items()}
        object.__setattr__(self, "_by_sensor", groups)
        object.__setattr__(self, "_index_arrays", tuple(np.asarray(s.taxels, dtype=np.intp) for s in self.sources))
        # Flat value indices (taxel * axes + axis) of each sensor's tips, tip by tip: what the parser picks.
        n_axes = len(AXES)
        picks = {
            key: tuple(n_axes * k + a for i in tips for k in self.sources[i].taxels for a in range(n_axes))
            for key, tips in groups.items()
        }
        object.__setattr__(self, "_picks", picks)
        object.__setattr__(self, "_max_pick", {key: max(p) for key, p in picks.items()})
        grouped = [i for tips in groups.values() for i in tips]
        order = None if grouped == list(range(len(grouped))) else np.argsort(grouped)
        object.__setattr__(self, "_profile_order", order)

    @property
    def sensors(self) -> tuple[str, ...]:
        """Sensor keys the map reads, in first-use order."""
        return tuple(self._by_sensor)

    def tips_of_sensor(self, sensor: str) -> tuple[int, ...]:
        """Profile tip indices whose taxels live in `sensor`."""
        return self._by_sensor[sensor]

    def taxel_index(self, tip: int) -> npt.NDArray[np.intp]:
        """Taxel indices (intp array) of profile tip `tip` inside its sensor."""
        return self._index_arrays[tip]

    def value_picks(self, sensor: str) -> tuple[int, ...]:
        """Flat value indices (taxel * axes + axis) the map reads from `sensor`, its tips in profile order."""
        return self._picks[sensor]

    def max_value_pick(self, sensor: str) -> int:
        """The largest flat value index the map reads from `sensor`."""
        return self._max_pick[sensor]

    @property
    def profile_order(self) -> npt.NDArray[np.intp] | None:
        """Row order that takes tips grouped sensor by sensor back to profile order (None: already in it)."""
        return self._profile_order

    def min_taxels(self, sensor: str) -> int:
        """The fewest taxels `sensor` must have for every mapped index to exist."""
        return 1 + max(max(self.sources[i].taxels) for i in self.tips_of_sensor(sensor))

    def label(self, sensor: str, taxel: int) -> str | None:
        """The profile name of a sensor taxel (`index_tip t05`), or None if no tip maps it."""
        for i in self._by_sensor.get(sensor, ()):
            taxels = self.sources[i].taxels
            if taxel in taxels:
                return f"{self.tips[i]} t{taxels.index(taxel):02d}"
        return None

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """The explicit form ({tip: {sensor, taxels}}), for rig.yaml and for storing with the data."""
        return {t: {"sensor": s.sensor, "taxels": list(s.taxels)} for t, s in zip(self.tips, self.sources)}


def per_tip_map(profile: HandProfile = DEFAULT_PROFILE) -> FingertipMap:
    """Preset "per_tip": fingertip i of the profile is sensor str(i + 1), taxels 0..n-1."""
    taxels = tuple(range(profile.taxels_per_tip))
    return FingertipMap(
        tips=profile.tip_names, sources=tuple(TipSource(str(i + 1), taxels) for i in range(profile.n_tips))
    )


def allegro_set_groups(
    profile: HandProfile = DEFAULT_PROFILE, group_order: Sequence[str] = ALLEGRO_SET_GROUP_ORDER
) -> dict[str, tuple[int, int]]:
    """Flat (start, stop) of each finger group (tip + pads) and of "palm" in the single-sensor set."""
    if sorted(group_order) != sorted(ALLEGRO_FINGERS):
        order = tuple(group_order)
        raise XelaConfigError(f"allegro_set group order {order!r} must list each of {ALLEGRO_FINGERS} once")
    groups: dict[str, tuple[int, int]] = {}
    start = 0
    for finger in group_order:
        stop = start + profile.taxels_per_tip + PADS_PER_FINGER[finger] * PAD_TAXELS
        groups[finger] = (start, stop)
        start = stop
    groups["palm"] = (start, start + PALM_PADS * PALM_PAD_TAXELS)
    return groups


def allegro_set_total_taxels(profile: HandProfile = DEFAULT_PROFILE) -> int:
    """Taxels in the single-sensor Allegro set (fingertips + finger pads + palm pads)."""
    return allegro_set_groups(profile)["palm"][1]


def allegro_set_map(
    profile: HandProfile = DEFAULT_PROFILE,
    group_order: Sequence[str] = ALLEGRO_SET_GROUP_ORDER,
    tip_first: bool = True,
    sensor: str = "1",
) -> FingertipMap:
    """Preset "allegro_set" (an assumption; see the module docstring): each tip a contiguous block.

    tip_first: the tip is the first block of its finger group (else the last, after the pads).
    """
    groups = allegro_set_groups(profile, group_order)
    n = profile.taxels_per_tip
    sources = []
    for tip in profile.fingertips:
        start, stop = groups[tip.finger]
        first = start if tip_first else stop - n
        sources.append(TipSource(sensor, tuple(range(first, first + n))))
    return FingertipMap(tips=profile.tip_names, sources=tuple(sources))


def _explicit_map(spec: Mapping[str, Any], profile: HandProfile) -> FingertipMap:
    missing = [t for t in profile.tip_names if t not in spec]
    extra = [t for t in spec if t not in profile.tip_names]
    if missing or extra:
        raise XelaConfigError(
            f"fingertip map names {sorted(spec)}; the hand profile's fingertips are {list(profile.tip_names)}"
            f" (missing {missing}, unknown {extra}): check the fingertip map in the rig config"
        )
    sources = []
    for tip in profile.tip_names:
        entry = spec[tip]
        if not isinstance(entry, Mapping) or "sensor" not in entry or "taxels" not in entry:
            raise XelaConfigError(
                f"fingertip map entry for {tip} must be {{sensor: KEY, taxels: [indices]}}, got {entry!r}"
            )
        taxels = entry["taxels"]
        if isinstance(taxels, str) or not isinstance(taxels, Sequence):
            raise XelaConfigError(f"fingertip map: taxels of {tip} must be a list of indices, got {taxels!r}")
        ok = all(isinstance(k, int) and not isinstance(k, bool) and k >= 0 for k in taxels)
        if not ok or len(set(taxels)) != len(taxels):
            raise XelaConfigError(f"fingertip map: taxels of {tip} must be distinct non-negative integers")
        if len(taxels) != profile.taxels_per_tip:
            raise XelaConfigError(
                f"fingertip map lists {len(taxels)} taxels for {tip}; the hand profile has {profile.taxels_per_tip}"
                " per fingertip: check the fingertip map"
            )
        sources.append(TipSource(str(entry["sensor"]), tuple(int(k) for k in taxels)))
    return FingertipMap(tips=profile.tip_names, sources=tuple(sources))


def resolve_fingertip_map(
    spec: str | Mapping[str, Any] | FingertipMap, profile: HandProfile = DEFAULT_PROFILE
) -> FingertipMap:
    """A preset name, an explicit {tip: {sensor, taxels}} mapping (or its JSON text), or a map: validated."""
    if isinstance(spec, FingertipMap):
        if spec.tips != profile.tip_names:
            raise XelaConfigError(f"fingertip map is for tips {spec.tips}, the hand profile has {profile.tip_names}")
        return spec
    if isinstance(spec, str):
        text = spec.strip()
        if text == PER_TIP:
            return per_tip_map(profile)
        if text == ALLEGRO_SET:
            return allegro_set_map(profile)
        if text.startswith("{"):
            # draccus hands a dict given on the command line over as its text (JSON or Python repr).
            try:
                spec = json.loads(text)
            except json.JSONDecodeError:
                try:
                    spec = ast.literal_eval(text)
                except (ValueError, SyntaxError):
                    raise XelaConfigError(f"fingertip map {text!r} is not a valid mapping") from None
        else:
            raise XelaConfigError(f"unknown fingertip map preset {text!r}; presets: {', '.join(PRESETS)}")
    if not isinstance(spec, Mapping):
        raise XelaConfigError(f"fingertip map must be a preset name or a mapping, got {type(spec).__name__}")
    return _explicit_map(spec, profile)
