"""Property-based tests of every parser that reads outside input (the short form of `make fuzz`).

Each parser keeps its promise on any input: it returns a decoded value or raises its own typed error,
never anything else; and what it accepts decodes to exactly what was sent.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from reliability import fuzz_targets as ft  # noqa: E402
from tasa_data.datasets import sidecar  # noqa: E402
from tasa_data.drivers.allegro import protocol as proto  # noqa: E402
from tasa_data.drivers.dynamixel import protocol as dxp  # noqa: E402
from tasa_data.drivers.xela.fake import FakeXelaServer  # noqa: E402
from tasa_data.drivers.xela.protocol import XelaFrameError, parse_frame  # noqa: E402
from tasa_data.hand import DEFAULT_PROFILE  # noqa: E402

FEW = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SOME = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def leader():
    h = ft.LeaderReplyHarness()
    yield h
    h.close()


# ----- Dynamixel -----
@FEW
@given(
    dxl_id=st.integers(0, dxp.MAX_ID),
    instruction=st.integers(0, 255),
    params=st.binary(max_size=64),
    junk=st.binary(max_size=40),
    cut=st.integers(1, 16),
)
def test_dynamixel_parser_recovers_every_packet_after_junk_in_any_chunking(dxl_id, instruction, params, junk, cut):
    packet = dxp.build_packet(dxl_id, instruction, params)
    stream = junk + packet
    parser = dxp.PacketParser()
    out = []
    for i in range(0, len(stream), cut):
        out += parser.feed(stream[i : i + cut])
    assert dxp.Packet(dxl_id, instruction, bytes(params)) in out


@FEW
@given(st.binary(max_size=300))
def test_dynamixel_parser_never_raises_and_every_packet_has_a_good_crc(data):
    for p in dxp.PacketParser().feed(data):
        again = dxp.PacketParser().feed(dxp.build_packet(p.id, p.instruction, p.params))
        assert again == [p]


@SOME
@given(st.lists(st.integers(-(2**31), 2**31 - 1), min_size=DEFAULT_PROFILE.n_joints, max_size=DEFAULT_PROFILE.n_joints))
def test_leader_decodes_every_sync_read_reply_exactly(leader, positions):
    reply = b"".join(
        dxp.build_status(i, 0, p.to_bytes(4, "little", signed=True)) for i, p in zip(leader.ids, positions)
    )
    leader.leader._prev_raw = None  # each example stands alone (no wrap-around tracking across examples)
    leader.leader._wraps = [0] * len(leader.ids)
    sample = leader.read(reply)
    assert sample is not None
    assert sample.counts.tolist() == positions


@FEW
@given(st.binary(max_size=400))
def test_leader_counts_any_reply_as_a_sample_or_a_typed_failure(leader, reply):
    before = sum(leader.failures_by_kind().values())
    sample = leader.read(reply)
    if sample is None:
        assert sum(leader.failures_by_kind().values()) == before + 1
    else:
        assert sample.counts.shape == (len(leader.ids),)


@FEW
@given(st.binary(max_size=300))
def test_fake_chain_answers_or_ignores_any_instruction_bytes(data):
    t = ft.dynamixel_fake_target()
    assert t.run(data).split(":")[0] in ("accepted", "rejected")


# ----- Allegro CAN -----
@FEW
@given(st.lists(st.floats(-2.8, 2.8), min_size=proto.JOINTS_PER_FINGER, max_size=proto.JOINTS_PER_FINGER))
def test_finger_pose_round_trips_within_half_a_count(q):
    back = proto.decode_finger_pose(proto.encode_finger_pose(q))
    assert np.allclose(back, q, atol=proto.RAD_PER_COUNT / 2 + 1e-12)


@FEW
@given(st.binary(max_size=16).filter(lambda b: len(b) != proto.FINGER_DLC))
def test_finger_payload_of_wrong_length_is_a_typed_error(data):
    with pytest.raises(proto.AllegroFrameError):
        proto.decode_finger_pose(data)
    with pytest.raises(proto.AllegroFrameError):
        proto.decode_torques(data)


@FEW
@given(st.binary(min_size=0, max_size=80))
def test_any_can_frame_is_decoded_or_rejected_with_a_reason(data):
    label = ft.allegro_frames_target().run(data)
    assert label.startswith(("accepted:", "rejected:"))


@FEW
@given(st.binary(min_size=0, max_size=80))
def test_simulated_hand_never_applies_pwm_beyond_the_global_cap(data):
    assert ft.allegro_fake_rx_target().run(data) == "handled"


@FEW
@given(value=st.floats(allow_nan=True, allow_infinity=False), cap=st.integers(0, 1200))
def test_clamp_pwm_stays_within_its_cap_and_nan_is_zero(value, cap):
    v = proto.clamp_pwm(value, cap)
    assert -cap <= v <= cap
    if math.isnan(value):
        assert v == 0


def test_clamp_pwm_of_infinity_is_the_cap():
    assert proto.clamp_pwm(math.inf, 300) == 300
    assert proto.clamp_pwm(-math.inf, 300) == -300


# ----- XELA -----
@pytest.fixture(scope="module")
def xela_servers():
    return {layout: FakeXelaServer(layout=layout) for layout in ("per_tip", "allegro_set")}


@SOME
@given(
    layout=st.sampled_from(("per_tip", "allegro_set")),
    counts=st.lists(st.integers(2, 0xFFFF), min_size=DEFAULT_PROFILE.n_tactile, max_size=DEFAULT_PROFILE.n_tactile),
    counter=st.integers(0, 2**40),
    as_bytes=st.booleans(),
)
def test_xela_frame_decodes_to_exactly_the_counts_sent(xela_servers, layout, counts, counter, as_bytes):
    server = xela_servers[layout]
    tips = np.asarray(counts, dtype=np.float64).reshape(DEFAULT_PROFILE.tactile_shape)
    server.source = lambda t: tips
    text = server.build_frame(counter, 0.0)
    frame = parse_frame(text.encode() if as_bytes else text, server.fingertip_map)
    assert frame.counter == counter
    assert frame.raw.dtype == np.float32
    np.testing.assert_array_equal(frame.raw, tips.astype(np.float32))


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=6), children, max_size=5),
    max_leaves=20,
)


@FEW
@given(st.one_of(st.binary(max_size=400), json_values.map(lambda v: json.dumps(v))))
def test_xela_parser_returns_a_frame_none_or_a_typed_rejection(message):
    try:
        frame = parse_frame(message, "per_tip")
    except XelaFrameError as e:
        assert e.reason in (
            "too_large",
            "not_json",
            "not_object",
            "bad_counter",
            "missing_sensor",
            "bad_sensor",
            "wrong_count",
            "bad_values",
            "out_of_range",
            "dropout",
        )
    else:
        assert frame is None or frame.raw.shape == DEFAULT_PROFILE.tactile_shape


def test_xela_parser_refuses_an_oversized_message_before_decoding_it():
    with pytest.raises(XelaFrameError) as e:
        parse_frame("[" * 2000 + "]" * 2000, "per_tip", max_message_bytes=1000)
    assert e.value.reason == "too_large"


# ----- sidecar -----
records = st.builds(
    sidecar.EpisodeRecord,
    episode_index=st.integers(0, 10**6),
    task=st.sampled_from(("self_touch", "pencil", "coin", "clip")),
    condition=st.dictionaries(st.sampled_from(("diameter", "angle", "x")), st.floats(-100, 100), max_size=3),
    split=st.sampled_from(("train", "test")),
    outcome=st.sampled_from(("unlabelled", "success", "failure")),
    rig=st.sampled_from(sidecar.RIGS),
    length=st.integers(0, 10**5),
    baseline=st.none() | st.lists(st.floats(0, 65535), max_size=12),
)


@FEW
@given(st.lists(records, max_size=4, unique_by=lambda r: r.episode_index))
def test_sidecar_round_trips_every_valid_record(recs):
    text = "".join(r.to_json() + "\n" for r in recs)
    back = sidecar.parse_episodes(text)
    assert back == sorted(recs, key=lambda r: r.episode_index)


@FEW
@given(st.one_of(st.text(max_size=300), json_values.map(lambda v: json.dumps(v))))
def test_sidecar_text_is_parsed_or_refused_with_a_sidecar_error(text):
    try:
        sidecar.parse_episodes(text)
    except sidecar.SidecarError:
        pass


@FEW
@given(st.binary(max_size=300))
def test_sidecar_target_never_lets_an_unexpected_error_out_on_utf8_input(data):
    # Valid UTF-8 only here: invalid bytes are the known bug below.
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return
    try:
        sidecar.parse_episodes(text)
    except sidecar.SidecarError:
        pass


def test_sidecar_with_invalid_utf8_is_a_sidecar_error(tmp_path):
    path = sidecar.episodes_path(tmp_path)
    path.parent.mkdir(parents=True)
    path.write_bytes(b'{"episode_index":0,"task":"pencil\xff"}\n')
    with pytest.raises(sidecar.SidecarError):
        sidecar.read_episodes(tmp_path)


def test_dataset_info_with_invalid_utf8_is_a_sidecar_error(tmp_path):
    path = tmp_path / sidecar.DATASET_FILE
    path.parent.mkdir(parents=True)
    path.write_bytes(b'{"rig": "sim\xfe"}')
    with pytest.raises(sidecar.SidecarError):
        sidecar.read_dataset_info(tmp_path)


def test_sidecar_record_with_nan_is_refused_when_read():
    line = '{"episode_index":0,"task":"pencil","condition":{"diameter":NaN}}'
    with pytest.raises(sidecar.SidecarError):
        sidecar.parse_episodes(line)


# ----- rig config files -----
@pytest.fixture(scope="module")
def rig_target():
    t = ft.rig_config_target(full_parse_every=0)
    yield t
    t.close()


@SOME
@given(json_values.filter(lambda v: isinstance(v, dict)))
def test_rig_config_mapping_is_loaded_or_refused_with_a_one_line_error(rig_target, doc):
    assert rig_target.run(b"J" + json.dumps(doc).encode()).split(":")[0] in ("accepted", "rejected")


def test_rig_config_seeds_load(rig_target):
    for s in ft.rig_config_seeds():
        assert rig_target.run(s) == "accepted", s[:80]


def _record_main(tmp_path, text: str, *flags: str) -> int:
    from tasa_data.recorders.record_cli import main

    path = tmp_path / "rig.yaml"
    path.write_text(text)
    return main([f"--config_path={path}", *flags])


@pytest.mark.parametrize("text", ["- 1\n- 2\n", "just a string\n"])
def test_rig_config_that_is_not_a_mapping_exits_with_a_one_line_error(tmp_path, text, capsys):
    assert _record_main(tmp_path, text) == 2
    assert "error:" in capsys.readouterr().err


def test_infinite_episode_length_exits_with_a_one_line_error(tmp_path, capsys):
    assert _record_main(tmp_path, "rig: fake\n", "--episode_s=inf", f"--root={tmp_path / 'data'}") == 2


def test_yaml_python_tags_do_not_execute_anything(tmp_path, capsys):
    marker = tmp_path / "executed"
    text = f"rig: !!python/object/apply:os.system ['touch {marker}']\n"
    assert _record_main(tmp_path, text, f"--root={tmp_path / 'data'}") == 2
    assert not marker.exists()


def test_huge_episode_length_exits_with_a_one_line_error(tmp_path, capsys):
    # Found by `make fuzz`: a finite episode_s whose frame count overflows (1e308 s x 10 Hz).
    assert _record_main(tmp_path, "rig: fake\n", "--episode_s=1e308", f"--root={tmp_path / 'data'}") == 2
    assert "frames per episode" in capsys.readouterr().err


def test_parse_config_turns_a_misshapen_file_into_a_cli_error(tmp_path):
    from tasa_data.cli import CliError, parse_config
    from tasa_data.recorders.record_cli import RecordConfig

    path = tmp_path / "rig.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(CliError):
        parse_config(RecordConfig, ["--config_path", str(path)], "tasa-record")
