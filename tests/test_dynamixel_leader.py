"""The leader driver through the real dynamixel-sdk (PortHandler, PacketHandler, GroupSyncRead) on the fake chain."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tasa_data.drivers.dynamixel import protocol as dxp
from tasa_data.drivers.dynamixel.driver import (
    FAILURE_KINDS,
    DynamixelConfigError,
    DynamixelError,
    DynamixelLeader,
    DynamixelLeaderConfig,
    LeaderDisconnectedError,
    LeaderNotFoundError,
    LeaderReadError,
    LeaderSample,
)
from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain
from tasa_data.drivers.dynamixel.port import INJECTED_LATENCY_MS, SDK_LATENCY_TIMER_MS
from tasa_data.drivers.errors import DriverConfigError, DriverError
from tasa_data.hand import DEFAULT_PROFILE

N = DEFAULT_PROFILE.n_joints
IDS = tuple(range(11, 11 + N))


def wait_for(cond, timeout: float = 10.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.005)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def leaders():
    made: list[DynamixelLeader] = []
    yield made
    for leader in made:
        leader.disconnect()


@pytest.fixture
def make(leaders):
    def _make(chain: FakeDynamixelChain, **kw) -> DynamixelLeader:
        kw.setdefault("baudrate", 4_000_000)
        kw.setdefault("latency_timer_ms", 1.0)
        kw.setdefault("ids", IDS)
        leader = DynamixelLeader(DynamixelLeaderConfig(port="fake-u2d2", **kw), serial=chain.serial())
        leaders.append(leader)
        return leader

    return _make


def test_decodes_negative_and_multi_turn_counts(make):
    chain = FakeDynamixelChain(IDS)
    counts = [0, 2048, -1, -3 * 4096 - 1024, 5 * 4096 + 7, 2**31 - 1, -(2**31), 123][:N]
    chain.set_positions(counts)
    leader = make(chain)
    leader.connect(start_reader=False)
    s = leader.read_once()
    assert isinstance(s, LeaderSample) and s.seq == 1
    assert s.counts.dtype == np.int64 and s.counts.tolist() == counts
    assert s.angles.dtype == np.float64
    np.testing.assert_allclose(s.angles, np.asarray(counts) * 2 * math.pi / 4096)
    assert s.angles[1] == pytest.approx(math.pi)


def test_unwraps_past_the_int32_wrap(make):
    chain = FakeDynamixelChain(IDS)
    start = [2**31 - 10] + [0] * (N - 1)
    chain.set_positions(start)
    leader = make(chain)
    leader.connect(start_reader=False)
    assert leader.read_once().counts[0] == 2**31 - 10
    chain.set_positions([2**31 + 10] + [0] * (N - 1))  # the register wraps to -2**31 + 10
    s = leader.read_once()
    assert s.counts[0] == 2**31 + 10


def test_connect_sets_return_delay_and_torque_off_but_not_baud(make):
    chain = FakeDynamixelChain(IDS, baudrate=1_000_000)
    for i in IDS:
        chain.set_register(i, dxp.ADDR_TORQUE_ENABLE, 1)
    assert chain.register(IDS[0], dxp.ADDR_RETURN_DELAY_TIME) == 250
    leader = make(chain, baudrate=1_000_000)
    leader.connect(start_reader=False)
    for i in IDS:
        assert chain.register(i, dxp.ADDR_RETURN_DELAY_TIME) == 0
        assert chain.register(i, dxp.ADDR_TORQUE_ENABLE) == 0
        assert chain.register(i, dxp.ADDR_BAUD_RATE) == dxp.baud_code(1_000_000)
    assert leader.models == dict.fromkeys(IDS, 1200)


def test_change_baudrate_only_on_request(make):
    chain = FakeDynamixelChain(IDS, baudrate=57600)
    leader = make(chain, baudrate=57600, change_baudrate_to=4_000_000)
    leader.connect(start_reader=False)
    assert all(chain.register(i, dxp.ADDR_BAUD_RATE) == dxp.baud_code(4_000_000) for i in IDS)
    assert leader.health()["baudrate"] == 4_000_000 and leader.read_once() is not None


def test_connect_names_missing_ids_and_wrong_baud(make):
    chain = FakeDynamixelChain(IDS)
    chain.missing_ids = {IDS[2], IDS[5]}
    with pytest.raises(LeaderNotFoundError, match=rf"IDs \[{IDS[2]}, {IDS[5]}\] did not answer") as e:
        make(chain, connect_retries=1).connect()
    assert "XL330-M288 (1200)" in str(e.value) and "fake-u2d2" in str(e.value)
    strict = FakeDynamixelChain(IDS, baudrate=57600)
    with pytest.raises(LeaderNotFoundError, match="check the baud rate"):
        make(strict, baudrate=1_000_000, connect_retries=1).connect()


def test_missing_serial_port_is_a_typed_error():
    leader = DynamixelLeader(DynamixelLeaderConfig(port="/dev/does-not-exist-u2d2"))
    with pytest.raises(LeaderNotFoundError, match="/dev/does-not-exist-u2d2"):
        leader.connect()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"ids": (1, 2, 2, 3)}, "more than once"),
        ({"baudrate": 4_500_000}, "not a Dynamixel baud rate"),
        ({"baudrate": 12345}, "not a Dynamixel baud rate"),
        ({"ids": (1, 300)}, "servo IDs"),
        ({"read_hz": -1.0}, "read_hz"),
        ({"max_consecutive_failures": 0}, "max_consecutive_failures"),
    ],
)
def test_config_errors_fail_at_load(kwargs, match):
    with pytest.raises(DynamixelConfigError, match=match) as e:
        DynamixelLeaderConfig(**kwargs)
    assert isinstance(e.value, DriverConfigError) and "\n" not in str(e.value)


def test_ids_must_match_the_profile():
    with pytest.raises(DynamixelConfigError, match=f"for {N} joints"):
        DynamixelLeader(DynamixelLeaderConfig(ids=tuple(range(1, N))))
    assert DynamixelLeader(DynamixelLeaderConfig()).ids == tuple(range(1, N + 1))


def test_reader_publishes_samples_and_health(make):
    chain = FakeDynamixelChain(IDS)
    t0 = time.monotonic()
    chain.set_position_source(lambda t: [int(1000 * (t - t0)) + k for k in range(N)])
    leader = make(chain, read_hz=200)
    with leader:
        wait_for(lambda: (leader.latest() or LeaderSample(None, None, 0, 0)).seq >= 20, what="20 samples")
        s = leader.latest()
        assert s.timestamp_ns <= time.monotonic_ns()
        assert np.all(np.diff(s.counts) == 1)  # one read, all joints from the same instant
        h = wait_for(lambda: (h := leader.health())["rate_hz"] > 0 and h, what="a rate")
        assert h["reads"] >= 20 and h["failures"] == 0 and h["age_s"] < 5 and h["reading"]
        assert set(h["failures_by_id"]) == set(IDS)
    assert not leader.health()["reading"]
    leader.connect(start_reader=False)  # the same port opens again after disconnect()
    assert leader.read_once().seq == 1


def test_failed_reads_never_publish_a_half_updated_vector(make):
    chain = FakeDynamixelChain(IDS, seed=1)
    a, b = [100] * N, [-7000] * N
    chain.set_position_source(lambda t: a if int(t * 400) % 2 else b)
    chain.drop_rate = 0.05
    leader = make(chain, read_hz=0, max_consecutive_failures=1000)
    leader.connect(start_reader=False)
    seen = set()
    for _ in range(300):
        s = leader.read_once()
        if s is not None:
            seen.add(tuple(s.counts.tolist()))
    h = leader.health()
    assert h["failures"] > 0 and h["reads"] > 0
    assert seen <= {tuple(a), tuple(b)}
    assert sum(h["failures_by_id"].values()) == h["failures"] == h["failures_by_kind"]["timeout"]


def test_corrupt_replies_are_counted_and_the_sample_ages(make):
    chain = FakeDynamixelChain(IDS, seed=2)
    chain.set_positions(list(range(N)))
    leader = make(chain, max_consecutive_failures=1000, max_stale_s=60)
    leader.connect(start_reader=False)
    first = leader.read_once()
    chain.corrupt_rate = 1.0
    assert leader.read_once() is None and leader.read_once() is None
    h1 = leader.health()
    assert h1["failures_by_kind"]["corrupt"] == 2 and sum(h1["failures_by_kind"].values()) == 2
    assert h1["consecutive_failures"] == 2
    assert h1["failures_by_id"][IDS[0]] == 2
    time.sleep(0.02)
    assert leader.health()["age_s"] > h1["age_s"]
    assert leader.latest() is first
    chain.corrupt_rate = 0.0
    assert leader.read_once().seq == 2 and leader.health()["consecutive_failures"] == 0


def test_delayed_replies(make):
    chain = FakeDynamixelChain(IDS)
    chain.delay_s = 0.001  # within the packet timeout: slower but fine
    leader = make(chain, max_consecutive_failures=3, max_stale_s=60)
    leader.connect(start_reader=False)
    assert leader.read_once() is not None
    chain.delay_s = 0.2  # far past it: counted timeouts, then the typed error
    assert leader.read_once() is None
    assert leader.read_once() is None
    chain.delay_s = 0.0
    time.sleep(0.3)  # let the late replies land, then they must not pass for a fresh read
    chain.delay_s = 0.2
    with pytest.raises(LeaderReadError, match="3 sync reads in a row failed"):
        leader.read_once()


def test_consecutive_failures_stop_the_reader_with_failing_ids(make):
    chain = FakeDynamixelChain(IDS)
    leader = make(chain, read_hz=200, max_consecutive_failures=5)
    with leader:
        wait_for(leader.latest, what="a sample")
        chain.missing_ids = {IDS[3], IDS[4]}
        err = wait_for(leader.error, what="the reader's error")
        assert isinstance(err, LeaderReadError) and isinstance(err, DriverError)
        assert err.failing_ids == (IDS[3], IDS[4]) and err.port == "fake-u2d2"
        assert f"IDs [{IDS[3]}, {IDS[4]}] do not answer a ping" in str(err)
        assert leader.latest() is not None  # the last good sample stays, ageing
        h = leader.health()
        assert h["error"] == str(err) and not h["reading"] and h["failures_by_id"][IDS[3]] >= 5
        with pytest.raises(LeaderReadError):
            leader.check()


def test_unplug_is_detected_and_reported_without_a_crash(make):
    chain = FakeDynamixelChain(IDS)
    leader = make(chain, read_hz=100)
    with leader:
        wait_for(leader.latest, what="a sample")
        chain.disconnect()
        t0 = time.monotonic()
        err = wait_for(leader.error, what="the unplug error")
        detected_s = time.monotonic() - t0
        assert isinstance(err, LeaderDisconnectedError) and "USB cable" in str(err)
        assert not leader.health()["reading"]
        print(f"unplug detected after {detected_s * 1e3:.0f} ms")
    # Reconnecting to a pulled cable fails with a typed error too.
    with pytest.raises(DriverError):
        leader.connect()


def _time_to_report_a_missing_servo(leader: DynamixelLeader, chain: FakeDynamixelChain) -> float:
    with leader:
        wait_for(leader.latest, what="a sample")
        chain.missing_ids = {IDS[-1]}
        t0 = time.monotonic()
        err = wait_for(leader.error, what="the reader's error")
        took = time.monotonic() - t0
    assert isinstance(err, LeaderReadError) and err.failing_ids == (IDS[-1],)
    return took


# Transactions that wait out the SDK's packet timeout before a missing servo is reported: the sync reads
# that fail in a row, then the two pings asking the missing servo whether it is still there.
_TIMEOUTS_TO_REPORT = 10 + 2


def test_injected_serial_gets_a_small_latency_allowance_so_a_missing_servo_shows_quickly(leaders):
    chain = FakeDynamixelChain(IDS)
    cfg = DynamixelLeaderConfig(port="fake-u2d2", baudrate=4_000_000, ids=IDS, read_hz=0, max_stale_s=60)
    assert cfg.latency_timer_ms is None and cfg.max_consecutive_failures == 10
    leader = DynamixelLeader(cfg, serial=chain.serial())
    leaders.append(leader)
    # No USB latency timer behind an injected object: not the FTDI default the SDK assumes.
    assert leader.latency_timer_ms == INJECTED_LATENCY_MS < SDK_LATENCY_TIMER_MS
    assert leader.health()["latency_timer_ms"] == INJECTED_LATENCY_MS
    took = _time_to_report_a_missing_servo(leader, chain)
    # With the SDK's 16 ms allowance each of those transactions waits at least 2 x 16 + 2 ms (about 0.4 s in
    # all); the injected allowance must report well inside that, however loaded the machine.
    assert took < _TIMEOUTS_TO_REPORT * (2 * SDK_LATENCY_TIMER_MS + 2) / 1e3, took


def test_configured_latency_timer_is_honoured_for_an_injected_serial(leaders):
    chain = FakeDynamixelChain(IDS)
    cfg = DynamixelLeaderConfig(
        port="fake-u2d2", baudrate=4_000_000, ids=IDS, read_hz=0, max_stale_s=60, latency_timer_ms=5.0
    )
    leader = DynamixelLeader(cfg, serial=chain.serial())
    leaders.append(leader)
    assert leader.latency_timer_ms == 5.0 and leader.latency_source == "config"
    took = _time_to_report_a_missing_servo(leader, chain)
    # Each timed-out transaction waits at least the configured 2 x 5 + 2 ms: a lower bound load cannot break.
    assert took >= _TIMEOUTS_TO_REPORT * (2 * 5.0 + 2) / 1e3, took


def test_serial_object_must_be_pyserial_like():
    class HalfSerial:
        def read(self, size=1):
            return b""

        def write(self, data):
            return len(data)

    with pytest.raises(DynamixelConfigError, match="lacks in_waiting, reset_input_buffer, close"):
        DynamixelLeader(DynamixelLeaderConfig(port="fake-u2d2", ids=IDS), serial=HalfSerial())


def test_health_has_every_key_and_failure_kind_from_the_start(make):
    chain = FakeDynamixelChain(IDS)
    leader = make(chain)
    before = leader.health()
    assert not before["connected"] and before["reads"] == 0 and before["age_s"] is None
    assert before["failures_by_kind"] == dict.fromkeys(FAILURE_KINDS, 0)
    assert before["failures_by_id"] == dict.fromkeys(IDS, 0)
    leader.connect(start_reader=False)
    leader.read_once()
    after = leader.health()
    assert set(after) == set(before) and set(after["failures_by_kind"]) == set(FAILURE_KINDS)
    assert after["connected"] and after["reads"] == 1 and not any(after["failures_by_kind"].values())


def test_stale_time_bounds_detection_at_slow_rates(make):
    chain = FakeDynamixelChain(IDS)
    leader = make(chain, read_hz=200, max_consecutive_failures=10**6, max_stale_s=0.2)
    with leader:
        wait_for(leader.latest, what="a sample")
        chain.drop_rate = 1.0
        err = wait_for(leader.error, what="the stale error")
        assert isinstance(err, LeaderReadError)


class GarbleSerial:
    """The fake chain's serial, but replies are replaced by scripted bytes once `garbage` is set."""

    def __init__(self, inner):
        self._inner = inner
        self.garbage: bytes | None = None
        self._pending = b""

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def __setattr__(self, name, value):
        if name in ("baudrate", "timeout"):
            setattr(self._inner, name, value)
        object.__setattr__(self, name, value)

    def write(self, data):
        n = self._inner.write(data)
        if self.garbage is not None:
            self._pending = self.garbage
        return n

    def read(self, size=1):
        if self.garbage is None:
            return self._inner.read(size)
        out, self._pending = self._pending[: max(size, 0)], self._pending[max(size, 0) :]
        return out

    @property
    def in_waiting(self):
        return len(self._pending) if self.garbage is not None else self._inner.in_waiting

    def reset_input_buffer(self):
        self._pending = b""
        self._inner.reset_input_buffer()


@pytest.fixture(scope="module")
def garbled():
    chain = FakeDynamixelChain(IDS, realtime=False)
    ser = GarbleSerial(chain.serial())
    cfg = DynamixelLeaderConfig(
        port="fake-u2d2", ids=IDS, latency_timer_ms=1.0, max_consecutive_failures=10**6, max_stale_s=1e6
    )
    leader = DynamixelLeader(cfg, serial=ser)
    leader.connect(start_reader=False)
    yield leader, ser
    leader.disconnect()


_status = st.builds(
    dxp.build_status, st.sampled_from((*IDS, 0, 0xFD)), st.integers(0, 255), st.binary(min_size=0, max_size=6)
)
_replies = st.lists(st.one_of(st.binary(max_size=32), _status), max_size=2 * N).map(b"".join)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_replies)
def test_random_replies_give_a_sample_or_a_counted_failure(garbled, reply: bytes):
    leader, ser = garbled
    before = leader.health()
    ser.garbage = reply
    try:
        s = leader.read_once()
    except DynamixelError as e:  # the only documented kind
        pytest.fail(f"a reader failure must be counted, not raised mid-run: {e}")
    finally:
        ser.garbage = None
    after = leader.health()
    if s is None:
        assert after["failures"] == before["failures"] + 1
    else:
        assert s.counts.shape == (N,) and after["reads"] == before["reads"] + 1
