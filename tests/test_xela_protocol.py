"""XELA frame parser and fingertip maps: decoding, the 368-taxel preset, every documented rejection, fuzzing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tasa_data.drivers.errors import DriverConfigError, DriverError
from tasa_data.drivers.xela.protocol import REJECT_REASONS, XelaFrame, XelaFrameError, parse_frame
from tasa_data.drivers.xela.taxel_map import (
    PAD_TAXELS,
    PADS_PER_FINGER,
    PALM_PAD_TAXELS,
    PALM_PADS,
    XelaConfigError,
    allegro_set_groups,
    allegro_set_map,
    allegro_set_total_taxels,
    resolve_fingertip_map,
)
from tasa_data.hand import ALLEGRO_FINGERS, DEFAULT_PROFILE, FOUR_FINGER_PROFILE

P = DEFAULT_PROFILE
N_TAX = P.taxels_per_tip


def sensor_obj(key: str, counts: np.ndarray, *, integer=True, data=True, calibrated=None) -> dict:
    """A 1.8-style sensor object written by hand (independent of the fake server)."""
    flat = np.asarray(counts, dtype=np.int64).reshape(-1)
    obj: dict = {"time": 1.0, "sensor": key, "model": "uSCu", "taxels": flat.size // 3}
    if data:
        obj["data"] = ",".join(f"{v:04X}" for v in flat)
    if integer:
        obj["integer"] = flat.tolist()
    if calibrated is not None:
        obj["calibrated"] = list(calibrated)
    obj["temp"] = [300.0] * (flat.size // 3)
    return obj


def frame_text(sensors: dict[str, dict], counter: int = 7, t: float = 1768365606.956) -> str:
    doc = {"message": counter, "time": t, "sensors": len(sensors), "type": "routine", "version": "1.8.0b"}
    doc.update(sensors)
    doc["sendtime"] = t + 0.001
    return json.dumps(doc)


def pattern(profile=P) -> np.ndarray:
    """Distinct counts per tip, taxel and axis."""
    tips, taxels, axes = profile.tactile_shape
    i, k, a = np.meshgrid(np.arange(tips), np.arange(taxels), np.arange(axes), indexing="ij")
    return (20000 + 1000 * i + 10 * k + a).astype(np.float64)


def per_tip_text(counts: np.ndarray, **kw) -> str:
    return frame_text({str(i + 1): sensor_obj(str(i + 1), counts[i], **kw) for i in range(counts.shape[0])})


# ----- decoding -----
def test_per_tip_values_decoded_per_tip_and_taxel():
    counts = pattern()
    frame = parse_frame(per_tip_text(counts), "per_tip", P)
    assert isinstance(frame, XelaFrame)
    assert frame.counter == 7 and math.isclose(frame.server_time, 1768365606.956)
    assert frame.raw.dtype == np.float32 and frame.raw.shape == P.tactile_shape
    np.testing.assert_array_equal(frame.raw, counts)
    assert frame.source == "integer"


def test_hex_and_integer_paths_agree():
    counts = np.random.default_rng(1).integers(0, 0x10000, size=P.tactile_shape)
    by_int = parse_frame(per_tip_text(counts, data=False), "per_tip", P)
    by_hex = parse_frame(per_tip_text(counts, integer=False), "per_tip", P)
    assert by_int.source == "integer" and by_hex.source == "data"
    np.testing.assert_array_equal(by_int.raw, by_hex.raw)
    np.testing.assert_array_equal(by_hex.raw, counts)


def test_explicit_map_in_any_sensor_and_taxel_order():
    counts = pattern()
    text = per_tip_text(counts)
    reverse = list(range(N_TAX))[::-1]
    # First tip read from sensor "2" backwards, the last tip from sensor "1": sensor order differs from tip order.
    spec = {P.tip_names[0]: {"sensor": "2", "taxels": reverse}, P.tip_names[-1]: {"sensor": "1", "taxels": reverse}}
    frame = parse_frame(text, spec, P)
    np.testing.assert_array_equal(frame.raw[0], counts[-1][::-1])
    np.testing.assert_array_equal(frame.raw[-1], counts[0][::-1])
    # Both tips inside one sensor, the second listed first in the sensor.
    one = {P.tip_names[0]: {"sensor": "1", "taxels": reverse}, P.tip_names[-1]: {"sensor": "1", "taxels": reverse}}
    frame = parse_frame(text, one, P)
    np.testing.assert_array_equal(frame.raw[0], counts[0][::-1])
    np.testing.assert_array_equal(frame.raw[-1], counts[0][::-1])


def test_tips_interleaved_across_sensors_come_back_in_profile_order():
    prof = FOUR_FINGER_PROFILE
    n = prof.taxels_per_tip
    both = pattern(prof)  # (4 tips, ...): sensor "1" holds tips 0 and 2, sensor "2" tips 1 and 3
    s1 = np.concatenate([both[0], both[2]])
    s2 = np.concatenate([both[1], both[3]])
    text = frame_text({"1": sensor_obj("1", s1), "2": sensor_obj("2", s2)})
    spec = {
        tip: {"sensor": "1" if i % 2 == 0 else "2", "taxels": list(range((i // 2) * n, (i // 2 + 1) * n))}
        for i, tip in enumerate(prof.tip_names)
    }
    fmap = resolve_fingertip_map(spec, prof)
    assert fmap.profile_order is not None
    np.testing.assert_array_equal(parse_frame(text, fmap, prof).raw, both)


def test_hex_without_fixed_width_is_still_decoded():
    counts = pattern()
    text = per_tip_text(counts, integer=False)
    doc = json.loads(text)
    doc["1"]["data"] = ",".join(f"{int(v):x}" for v in counts[0].reshape(-1))  # lower case, no zero pad
    frame = parse_frame(json.dumps(doc), "per_tip", P)
    np.testing.assert_array_equal(frame.raw, counts)


def test_calibrated_used_only_when_asked_and_present():
    counts = pattern()
    cal = [0.5] * (N_TAX * P.n_axes)
    text = frame_text({str(i + 1): sensor_obj(str(i + 1), counts[i], calibrated=cal) for i in range(P.n_tips)})
    assert parse_frame(text, "per_tip", P).source == "integer"
    frame = parse_frame(text, "per_tip", P, use_calibrated=True)
    assert frame.source == "calibrated" and np.all(frame.raw == np.float32(0.5))
    # Asked for but absent: counts, never newtons mixed with counts.
    assert parse_frame(per_tip_text(counts), "per_tip", P, use_calibrated=True).source == "integer"


def test_welcome_is_a_control_message():
    assert parse_frame('{"message": "Welcome"}', "per_tip", P) is None


def test_bytes_messages_are_accepted():
    counts = pattern()
    frame = parse_frame(per_tip_text(counts).encode(), "per_tip", P)
    np.testing.assert_array_equal(frame.raw, counts)


# ----- the 368-taxel single-sensor preset -----
def test_allegro_set_size_is_the_published_set():
    n_tips = len(ALLEGRO_FINGERS)
    n_finger_pads = sum(PADS_PER_FINGER.values())
    assert n_finger_pads == 11 and PALM_PADS == 3
    expected = n_tips * P.taxels_per_tip + n_finger_pads * PAD_TAXELS + PALM_PADS * PALM_PAD_TAXELS
    assert allegro_set_total_taxels(P) == expected
    groups = allegro_set_groups(P)
    assert groups["thumb"][0] == 0  # the thumb group opens the flat order


def test_allegro_set_preset_picks_the_documented_taxels():
    total = allegro_set_total_taxels(FOUR_FINGER_PROFILE)
    flat = np.zeros((total, 3), dtype=np.int64)
    flat[:, 0] = np.arange(total)  # x encodes the flat taxel index
    flat[:, 1] = 32768
    flat[:, 2] = 30000
    text = frame_text({"1": sensor_obj("1", flat)})
    fmap = resolve_fingertip_map("allegro_set", FOUR_FINGER_PROFILE)
    frame = parse_frame(text, fmap, FOUR_FINGER_PROFILE)
    n = FOUR_FINGER_PROFILE.taxels_per_tip
    thumb_group = n + PADS_PER_FINGER["thumb"] * PAD_TAXELS
    finger_group = n + PADS_PER_FINGER["index"] * PAD_TAXELS
    # Documented assumption: thumb tip = flat 0..n-1, then index, middle, ring groups, each tip first.
    expected_start = {
        "thumb_tip": 0,
        "index_tip": thumb_group,
        "middle_tip": thumb_group + finger_group,
        "ring_tip": thumb_group + 2 * finger_group,
    }
    for i, tip in enumerate(FOUR_FINGER_PROFILE.tip_names):
        start = expected_start[tip]
        np.testing.assert_array_equal(frame.raw[i, :, 0], np.arange(start, start + n), err_msg=tip)
    assert fmap.label("1", 0) == "thumb_tip t00"
    assert fmap.label("1", total - 1) is None  # the last palm taxel belongs to no tip
    # The default profile (index + thumb) reads the same places.
    two = parse_frame(text, "allegro_set", P)
    np.testing.assert_array_equal(two.raw[P.tip_names.index("thumb_tip"), :, 0], np.arange(n))


def test_allegro_set_alternatives_are_arguments():
    last = allegro_set_map(P, tip_first=False)
    thumb = last.sources[P.tip_names.index("thumb_tip")]
    group_stop = allegro_set_groups(P)["thumb"][1]
    assert thumb.taxels == tuple(range(group_stop - P.taxels_per_tip, group_stop))
    with pytest.raises(XelaConfigError):
        allegro_set_map(P, group_order=("thumb", "index"))


# ----- fingertip map validation -----
def test_explicit_map_round_trips_and_accepts_text():
    fmap = resolve_fingertip_map("per_tip", P)
    again = resolve_fingertip_map(fmap.to_dict(), P)
    assert again == fmap
    assert resolve_fingertip_map(json.dumps(fmap.to_dict()), P) == fmap
    assert resolve_fingertip_map(repr(fmap.to_dict()), P) == fmap  # draccus passes dicts as their repr


@pytest.mark.parametrize(
    "spec",
    [
        "no_such_preset",
        {"index_tip": {"sensor": "1", "taxels": list(range(N_TAX))}},  # thumb missing
        {t: {"sensor": "1", "taxels": list(range(N_TAX - 1))} for t in P.tip_names},  # too few taxels
        {t: {"sensor": "1", "taxels": [0] * N_TAX} for t in P.tip_names},  # repeated taxel
        {t: {"sensor": "1", "taxels": "0-29"} for t in P.tip_names},
        {t: {"taxels": list(range(N_TAX))} for t in P.tip_names},  # no sensor key
        "{not a dict",
    ],
)
def test_bad_fingertip_maps_are_config_errors(spec):
    with pytest.raises(XelaConfigError) as info:
        resolve_fingertip_map(spec, P)
    assert isinstance(info.value, DriverConfigError) and isinstance(info.value, DriverError)


# ----- rejections -----
def _with(counts: np.ndarray, edit) -> str:
    doc = json.loads(per_tip_text(counts))
    edit(doc)
    return json.dumps(doc)


def _drop_one_taxel(doc: dict) -> None:
    doc["2"]["integer"] = doc["2"]["integer"][:-3]


def _set_first_tip(value: int):
    def edit(doc: dict) -> None:
        doc["1"]["integer"] = [value] * len(doc["1"]["integer"])

    return edit


@pytest.mark.parametrize(
    ("text_or_edit", "reason"),
    [
        ('{"message": 3, "1": ', "not_json"),
        (b"\xff\xfe", "not_json"),
        ("[" * 100_000, "not_json"),
        ("[1, 2, 3]", "not_object"),
        (lambda d: d.pop("message"), "bad_counter"),
        (lambda d: d.update(message=-1), "bad_counter"),
        (lambda d: d.update(message=True), "bad_counter"),
        (lambda d: d.pop("2"), "missing_sensor"),
        (lambda d: d.update({"2": [1, 2]}), "missing_sensor"),
        (lambda d: (d["1"].pop("integer"), d["1"].pop("data")), "bad_sensor"),
        (lambda d: d["1"].update(taxels="thirty"), "bad_sensor"),
        (_drop_one_taxel, "wrong_count"),
        (lambda d: d["1"].update(integer=["1"] * len(d["1"]["integer"])), "bad_values"),
        (lambda d: d["1"].update(integer=[True] * len(d["1"]["integer"])), "bad_values"),
        (lambda d: (d["1"].pop("integer"), d["1"].update(data="zz")), "bad_values"),
        (lambda d: d["1"].update(integer=[70000] * len(d["1"]["integer"])), "out_of_range"),
        (lambda d: d["1"].update(integer=[-5] * len(d["1"]["integer"])), "out_of_range"),
        (_set_first_tip(0), "dropout"),
        (_set_first_tip(1), "dropout"),
    ],
)
def test_documented_rejections(text_or_edit, reason):
    text = text_or_edit if isinstance(text_or_edit, str | bytes) else _with(pattern(), text_or_edit)
    with pytest.raises(XelaFrameError) as info:
        parse_frame(text, "per_tip", P)
    assert info.value.reason == reason, str(info.value)


def test_wrong_count_message_names_the_sensor_and_expectation():
    with pytest.raises(XelaFrameError) as info:
        parse_frame(_with(pattern(), _drop_one_taxel), "per_tip", P)
    msg = str(info.value)
    n_vals = N_TAX * P.n_axes
    assert f'sent {n_vals - 3} values for sensor "2" (expected {n_vals} for {N_TAX} taxels)' in msg
    assert info.value.counter == 7  # known, so the client keeps counting gaps right


def test_dropout_rule_is_half_or_more():
    n_vals = N_TAX * P.n_axes
    counts = pattern()
    low_below_half = counts.copy()
    low_below_half[0].reshape(-1)[: n_vals // 2 - 1] = 0
    assert parse_frame(per_tip_text(low_below_half), "per_tip", P) is not None
    low_half = counts.copy()
    low_half[0].reshape(-1)[: n_vals // 2] = 1
    with pytest.raises(XelaFrameError, match="dropout"):
        parse_frame(per_tip_text(low_half), "per_tip", P)


def test_map_beyond_sensor_is_wrong_count_and_too_large_is_rejected():
    spec = {t: {"sensor": "1", "taxels": list(range(N_TAX, 2 * N_TAX))} for t in P.tip_names}
    with pytest.raises(XelaFrameError) as info:
        parse_frame(per_tip_text(pattern()), spec, P)
    assert info.value.reason == "wrong_count" and "check the fingertip map" in str(info.value)
    with pytest.raises(XelaFrameError) as info:
        parse_frame(per_tip_text(pattern()), "per_tip", P, max_message_bytes=100)
    assert info.value.reason == "too_large"


# ----- property tests: random JSON-like documents only ever give documented outcomes -----
json_scalars = st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=8)
json_values = st.recursive(
    json_scalars,
    lambda kids: st.lists(kids, max_size=6) | st.dictionaries(st.text(max_size=6), kids, max_size=6),
    max_leaves=24,
)
hex_strings = st.lists(st.text("0123456789abcdefABCDEF,xg ", max_size=5), max_size=8).map(",".join)
count_lists = st.lists(st.integers(-3, 0x10010) | st.floats(-1, 7e4) | st.booleans(), max_size=200)


def _mostly(draw, valid, invalid):
    """Draw from `valid` most of the time, so the fuzzer reaches the deep checks and the success path."""
    return draw(valid if draw(st.integers(0, 9)) < 7 else invalid)


@st.composite
def sensorish(draw, key):
    n_vals = N_TAX * P.n_axes
    obj = {}
    if draw(st.booleans()):
        obj["taxels"] = _mostly(draw, st.just(N_TAX), st.sampled_from([N_TAX - 1, 0, -1, "x", None, 1.5]))
    base = draw(st.integers(0, 0xFFFF))
    good_counts = st.lists(st.integers(0, 0xFFFF), min_size=n_vals, max_size=n_vals) | st.just([base] * n_vals)
    if draw(st.integers(0, 9)) < 7:
        obj["integer"] = _mostly(draw, good_counts, count_lists | json_values)
    if draw(st.booleans()):
        good_hex = good_counts.map(lambda c: ",".join(f"{v:04X}" for v in c))
        obj["data"] = _mostly(draw, good_hex, hex_strings | json_values)
    if draw(st.booleans()):
        good_cal = st.lists(st.floats(-10, 10), min_size=n_vals, max_size=n_vals)
        obj["calibrated"] = _mostly(draw, good_cal, st.lists(st.floats(), max_size=6) | json_values)
    return _mostly(draw, st.just(obj), json_values)


@st.composite
def frameish(draw):
    doc = draw(st.dictionaries(st.text(max_size=6), json_values, max_size=4))
    doc["message"] = _mostly(draw, st.integers(0, 2**40), st.integers(-2, -1) | json_values)
    for i in range(P.n_tips):
        if draw(st.integers(0, 9)):
            doc[str(i + 1)] = draw(sensorish(str(i + 1)))
    return json.dumps(doc)


def _check_outcome(text, use_calibrated=False):
    try:
        frame = parse_frame(text, "per_tip", P, use_calibrated=use_calibrated)
    except XelaFrameError as e:
        assert e.reason in REJECT_REASONS
        return
    if frame is not None:
        assert frame.raw.shape == P.tactile_shape and frame.raw.dtype == np.float32
        assert np.isfinite(frame.raw).all()
        if frame.source != "calibrated":
            assert frame.raw.min() >= 0 and frame.raw.max() <= 0xFFFF


@pytest.mark.filterwarnings("error")  # no numpy overflow/cast warnings on hostile input either
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frameish(), st.booleans())
def test_fuzz_frame_like_documents(text, use_calibrated):
    _check_outcome(text, use_calibrated)


@pytest.mark.filterwarnings("error")
@settings(max_examples=200, deadline=None)
@given(json_values.map(json.dumps) | st.text(max_size=50) | st.binary(max_size=50))
def test_fuzz_arbitrary_messages(message):
    _check_outcome(message)
