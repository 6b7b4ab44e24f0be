"""XelaStream against the fake XELA server: decoded values, baseline, counters and every injected fault."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from tasa_data.drivers.errors import DriverError
from tasa_data.drivers.xela.driver import (
    CONNECTION_LIMIT_FACTOR,
    REJECT_REASONS,
    XelaBaselineError,
    XelaConfig,
    XelaConfigError,
    XelaConnectionError,
    XelaStream,
)
from tasa_data.drivers.xela.fake import FakeXelaServer
from tasa_data.hand import DEFAULT_PROFILE

P = DEFAULT_PROFILE
TIMEOUT_S = 15.0  # generous: the test machine is shared and loaded


def wait_for(cond: Callable[[], bool], timeout: float = TIMEOUT_S, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def pattern(offset: float = 0.0) -> np.ndarray:
    tips, taxels, axes = P.tactile_shape
    i, k, a = np.meshgrid(np.arange(tips), np.arange(taxels), np.arange(axes), indexing="ij")
    return (20000 + 1000 * i + 10 * k + a + offset).astype(np.float64)


class SwitchableSource:
    """A fake-server source the test changes at will (what the simulated rig does with contacts)."""

    def __init__(self, counts: np.ndarray) -> None:
        self.counts = counts

    def __call__(self, t: float) -> np.ndarray:
        return self.counts


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    yield
    wait_for(
        lambda: not [t for t in threading.enumerate() if t.name.startswith("xela-")],
        timeout=10,
        what="xela threads to stop",
    )


@pytest.fixture
def source() -> SwitchableSource:
    return SwitchableSource(pattern())


@pytest.fixture
def server(source) -> Iterator[FakeXelaServer]:
    with FakeXelaServer(layout="per_tip", rate_hz=100, source=source) as srv:
        yield srv


def stream_for(url: str, **kw) -> XelaStream:
    kw.setdefault("connect_timeout_s", TIMEOUT_S)
    kw.setdefault("reconnect_min_s", 0.05)
    kw.setdefault("reconnect_max_s", 0.2)
    return XelaStream(XelaConfig(url=url, **kw), P)


def frames_after(stream: XelaStream, n: int) -> None:
    start = stream.health()["frames_received"]
    wait_for(lambda: stream.health()["frames_received"] >= start + n, what=f"{n} more frames")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----- values -----
def test_values_decoded_per_tip_and_taxel(server):
    with stream_for(server.url) as stream:
        sample = stream.latest()
        assert sample is not None
        assert sample.values.shape == P.tactile_shape and sample.values.dtype == np.float32
        np.testing.assert_array_equal(sample.raw, pattern())
        assert not sample.baseline_applied  # no baseline yet: values are raw, and say so
        np.testing.assert_array_equal(sample.values, sample.raw)
        assert sample.counter >= 1 and np.isfinite(sample.server_time)
        assert abs(time.monotonic_ns() - sample.timestamp_ns) < TIMEOUT_S * 1e9
        assert [t.name for t in threading.enumerate()].count("xela-client") == 1


@pytest.mark.parametrize("layout", ["per_tip", "allegro_set"])
def test_hex_and_integer_paths_agree_over_the_wire(layout):
    src = SwitchableSource(pattern())
    seen = {}
    for name, kw in {"integer": {"include_data": False}, "data": {"include_integer": False}}.items():
        with FakeXelaServer(layout=layout, source=src, **kw) as srv, stream_for(srv.url, fingertip_map=layout) as s:
            sample = s.latest()
            assert sample.source == name
            seen[name] = sample.raw
    np.testing.assert_array_equal(seen["integer"], seen["data"])
    np.testing.assert_array_equal(seen["data"], pattern())


def test_allegro_set_preset_picks_the_tips_out_of_the_whole_set(source):
    # The fake fills pads and palm with other resting values: a wrong pick would read those.
    with (
        FakeXelaServer(layout="allegro_set", source=source) as srv,
        stream_for(srv.url, fingertip_map="allegro_set") as stream,
    ):
        np.testing.assert_array_equal(stream.latest().raw, pattern())


def test_calibrated_values_when_asked(source):
    with FakeXelaServer(source=source, calibrated=True) as srv:
        with stream_for(srv.url, use_calibrated=True) as s:
            assert s.latest().source == "calibrated"
        with stream_for(srv.url) as s:
            assert s.latest().source == "integer"


# ----- baseline -----
def test_baseline_subtraction_and_raw_recovery(server, source):
    with stream_for(server.url) as stream:
        baseline = stream.capture_baseline(0.3)
        np.testing.assert_array_equal(baseline, pattern())
        np.testing.assert_array_equal(stream.baseline, baseline)
        press = np.zeros(P.tactile_shape)
        press[0, 5, 2] = 1500.0  # index tip, one taxel pressed along z
        press[-1, :, 0] = -40.0
        source.counts = pattern() + press
        wait_for(lambda: stream.latest().raw[0, 5, 2] == pattern()[0, 5, 2] + 1500.0, what="the press")
        sample = stream.latest()
        assert sample.baseline_applied
        np.testing.assert_allclose(sample.values, press, atol=1e-3)
        np.testing.assert_array_equal(sample.values + stream.baseline, sample.raw)  # raw stays recoverable
        assert stream.health()["baseline_set"]


def test_set_baseline_accepts_stored_forms_and_rejects_wrong_shapes(server):
    with stream_for(server.url) as stream:
        stored = pattern(-5.0).astype(np.float32).reshape(-1)  # flattened, as a dataset keeps it
        stream.set_baseline(stored)
        frames_after(stream, 1)
        np.testing.assert_allclose(stream.latest().values, np.full(P.tactile_shape, 5.0))
        with pytest.raises(XelaBaselineError):
            stream.set_baseline(np.zeros((P.n_tips, P.taxels_per_tip - 1, P.n_axes)))
        with pytest.raises(XelaBaselineError):
            stream.set_baseline(np.full(P.tactile_shape, np.nan))
        stream.set_baseline(None)
        frames_after(stream, 1)
        assert not stream.latest().baseline_applied


def test_capture_baseline_without_frames_is_a_typed_error():
    stream = stream_for(f"ws://127.0.0.1:{free_port()}")
    stream.connect(wait=False)
    try:
        with pytest.raises(XelaBaselineError, match="no XELA frames"):
            stream.capture_baseline(0.2)
        assert stream.baseline is None
    finally:
        stream.disconnect()


# ----- counters and faults -----
def test_counter_jump_counts_dropped_frames(server):
    with stream_for(server.url) as stream:
        frames_after(stream, 3)
        assert stream.health()["dropped"] == 0
        server.inject("counter_jump", 5)
        wait_for(lambda: stream.health()["dropped"] >= 5, what="dropped frames")
        frames_after(stream, 3)
        assert stream.health()["dropped"] == 5


def test_malformed_frame_is_rejected_counted_and_survived(server):
    with stream_for(server.url) as stream:
        server.inject("malformed")
        wait_for(lambda: stream.health()["rejected"]["not_json"] == 1, what="the rejection")
        frames_after(stream, 3)
        h = stream.health()
        assert h["rejected_total"] == 1 and h["dropped"] == 0  # rejected, not counted twice as a gap
        assert stream.error() is None and h["connected"]
        np.testing.assert_array_equal(stream.latest().raw, pattern())


@pytest.mark.parametrize(("fault", "reason"), [("wrong_count", "wrong_count"), ("dropout", "dropout")])
def test_bad_frames_are_rejected_with_their_reason(server, fault, reason):
    with stream_for(server.url) as stream:
        server.inject(fault, 3)
        wait_for(lambda: stream.health()["rejected"][reason] == 3, what=f"{reason} rejections")
        frames_after(stream, 3)
        h = stream.health()
        assert h["dropped"] == 0 and h["rejected_total"] == 3
        assert stream.latest().raw.min() > 1  # the dropout never became the latest sample
        assert reason in h["last_problem"]


def test_stall_shows_as_growing_age_then_recovers(server):
    with stream_for(server.url, stale_after_s=0.2) as stream:
        frames_after(stream, 3)
        server.stall(1.5)
        wait_for(lambda: stream.health()["age_s"] > 0.6, what="age to grow")
        h = stream.health()
        assert h["stale"] and h["connected"] and h["reconnects"] == 0
        first_age = h["age_s"]
        wait_for(lambda: stream.health()["age_s"] > first_age + 0.1 or not stream.health()["stale"], what="older")
        wait_for(lambda: not stream.health()["stale"], what="frames after the stall")
        assert stream.health()["reconnects"] == 0


def test_disconnect_reconnects(server):
    with stream_for(server.url) as stream:
        frames_after(stream, 3)
        server.disconnect_clients()
        wait_for(lambda: stream.health()["reconnects"] >= 1, what="a reconnect")
        frames_after(stream, 5)
        assert stream.health()["connected"] and stream.error() is None


def test_server_restart_on_the_same_port_reconnects(source):
    srv = FakeXelaServer(source=source).start()
    port = int(srv.url.rsplit(":", 1)[1])
    stream = stream_for(srv.url)
    try:
        stream.connect()
        frames_after(stream, 3)
        srv.stop()
        wait_for(lambda: not stream.connected and not stream.health()["connected"], what="the disconnect")
        old_last = stream.latest().counter
        wait_for(lambda: stream.health()["connect_failures"] >= 1, what="failed reconnect attempts")
        srv = FakeXelaServer(source=source, port=port).start()
        wait_for(lambda: stream.health()["reconnects"] >= 1, what="the reconnect")
        frames_after(stream, 3)
        h = stream.health()
        assert stream.connected and h["connected"]
        # The frames missed while the server was down are never "dropped" (the counter cannot tell how many
        # there were; the outage shows in age_s), even when the new server's count passed the old one before
        # the stream got back (a slow, loaded machine).
        assert h["dropped"] == 0
        # The new server counts from 1 again: one counter reset, unless its count had already passed the old.
        if stream.latest().counter < old_last:
            assert h["counter_resets"] == 1
        else:
            assert h["counter_resets"] <= 1
    finally:
        stream.disconnect()
        srv.stop()


def test_an_oversized_message_is_skipped_and_the_connection_kept(server):
    limit = 20_000
    server.oversized_bytes = 3 * limit  # over max_message_bytes, under the connection limit
    with stream_for(server.url, max_message_bytes=limit) as stream:
        frames_after(stream, 3)
        server.inject("oversized")
        wait_for(lambda: stream.health()["rejected"]["too_large"] == 1, what="a too_large rejection")
        frames_after(stream, 3)
        h = stream.health()
        assert h["reconnects"] == 0 and h["rejected_total"] == 1 and stream.connected
        assert h["dropped"] == 0  # the skipped frame is counted once, as rejected, not again as a gap
        assert stream.error() is None


def test_a_message_over_the_connection_limit_drops_the_connection_then_reconnects(server):
    limit = 20_000
    server.oversized_bytes = 2 * CONNECTION_LIMIT_FACTOR * limit  # refused before it is read into memory
    with stream_for(server.url, max_message_bytes=limit) as stream:
        frames_after(stream, 3)
        server.inject("oversized")
        wait_for(lambda: stream.health()["rejected"]["too_large"] == 1, what="a too_large rejection")
        wait_for(lambda: stream.health()["reconnects"] >= 1, what="the reconnect")
        frames_after(stream, 3)
        assert stream.error() is None and stream.connected


def test_every_frame_oversized_gives_no_sample_and_no_error(source):
    with FakeXelaServer(layout="allegro_set", source=source) as srv:
        stream = stream_for(srv.url, fingertip_map="allegro_set", max_message_bytes=2000)
        stream.connect(wait=False)
        try:
            wait_for(lambda: stream.health()["rejected"]["too_large"] >= 1, what="a too_large rejection")
            assert stream.latest() is None and stream.error() is None
        finally:
            stream.disconnect()


def test_health_has_every_key_and_rejection_reason_from_the_start(server):
    stream = stream_for(server.url)
    before = stream.health()
    assert before["rejected"] == dict.fromkeys(REJECT_REASONS, 0) and before["rejected"]["not_json"] == 0
    assert not before["connected"] and not stream.connected and before["age_s"] is None
    with stream:
        frames_after(stream, 3)
        running = stream.health()
        assert stream.connected
    assert set(running) == set(before) and set(running["rejected"]) == set(REJECT_REASONS)
    assert set(stream.health()) == set(before) and not stream.connected


def test_rate_and_health_fields(server):
    with stream_for(server.url) as stream:
        wait_for(lambda: stream.health()["frames_received"] >= 20, what="frames")
        h = stream.health()
        for key in ("frames_received", "dropped", "rejected", "reconnects", "rate_hz", "age_s", "stale", "counter"):
            assert key in h
        assert h["rate_hz"] > 0 and h["age_s"] >= 0


# ----- connection and config errors -----
def test_no_server_is_a_typed_error_naming_the_url():
    url = f"ws://127.0.0.1:{free_port()}"
    stream = stream_for(url, connect_timeout_s=0.5)
    with pytest.raises(XelaConnectionError) as info:
        stream.connect()
    assert url in str(info.value) and isinstance(info.value, DriverError)


def test_wrong_fingertip_map_is_reported_on_connect(server):
    spec = {t: {"sensor": "9", "taxels": list(range(P.taxels_per_tip))} for t in P.tip_names}
    stream = stream_for(server.url, fingertip_map=spec, connect_timeout_s=1.0)
    with pytest.raises(XelaConnectionError, match="missing_sensor"):
        stream.connect()


@pytest.mark.parametrize(
    "kw",
    [
        {"url": "http://127.0.0.1:5000"},
        {"fingertip_map": "no_such_preset"},
        {"baseline_s": 0},
        {"max_message_bytes": -1},
        {"reconnect_min_s": 1.0, "reconnect_max_s": 0.5},
        {"dropout_fraction": 0.0},
    ],
)
def test_bad_config_is_rejected_before_connecting(kw):
    with pytest.raises(XelaConfigError):
        XelaStream(XelaConfig(**kw), P)
