"""The inter-process CAN link the simulated hand is reached over: frames, reconnects, drops, and link loss."""

import shutil
import tempfile
import threading
import time

import can
import pytest

from tasa_data.drivers.allegro import can_link
from tasa_data.drivers.allegro.can_link import CanLinkBus, link_pair


def wait_for(cond, timeout=10.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def paths():
    # Unix socket paths are limited to about 100 characters: keep the directory short.
    d = tempfile.mkdtemp(prefix="tl-", dir="/tmp")
    yield link_pair(d)
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def buses(paths):
    """Open ends, shut down after the test whatever it did with them."""
    opened: list[can.BusABC] = []

    def open_end(channel, **kw):
        bus = CanLinkBus(channel, **kw)
        opened.append(bus)
        return bus

    yield open_end
    for bus in opened:
        bus.shutdown()


def recv_n(bus, n, timeout=10.0):
    out = []
    deadline = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        msg = bus.recv(timeout=0.1)
        if msg is not None:
            out.append(msg)
    return out


FRAMES = [
    can.Message(arbitration_id=0x204, data=bytes([3, 0, 0, 0, 0, 0]), is_extended_id=False, timestamp=1000.25),
    can.Message(arbitration_id=0x200, is_remote_frame=True, dlc=0, is_extended_id=False, timestamp=1000.5),
    can.Message(arbitration_id=0x220, is_remote_frame=True, dlc=8, is_extended_id=False, timestamp=1000.75),
    can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02\x03\x04\x05\x06\x07\x08", is_extended_id=True, timestamp=2.0),
    can.Message(arbitration_id=0, is_error_frame=True, dlc=0, is_extended_id=False, timestamp=3.0),
    can.Message(arbitration_id=0x104, data=b"", is_extended_id=False, timestamp=4.0),
]


def connected_ends(paths, buses, direction):
    """(sending end, receiving end) of a connected link, for "driver->hand" or "hand->driver"."""
    drv_path, hand_path = paths
    hand = buses(hand_path)
    drv = buses(drv_path, peer=hand_path)
    if direction == "driver->hand":
        return drv, hand
    assert hand.recv(timeout=1.0) is None  # the hand's end takes the connection while it waits
    return hand, drv


def assert_same_frame(got, sent):
    assert got.arbitration_id == sent.arbitration_id
    assert got.dlc == sent.dlc
    assert got.is_remote_frame == sent.is_remote_frame
    assert got.is_error_frame == sent.is_error_frame
    assert got.is_extended_id == sent.is_extended_id
    assert got.timestamp == sent.timestamp  # the sender's time, not the receiver's
    if not sent.is_remote_frame:
        assert bytes(got.data) == bytes(sent.data)


@pytest.mark.parametrize("direction", ["driver->hand", "hand->driver"])
def test_frames_round_trip_with_flags_and_sender_timestamp(paths, buses, direction):
    src, dst = connected_ends(paths, buses, direction)
    for msg in FRAMES:
        src.send(msg)
    got = recv_n(dst, len(FRAMES))
    assert len(got) == len(FRAMES)
    for g, s in zip(got, FRAMES, strict=True):
        assert_same_frame(g, s)
    assert src.frames_dropped == 0


@pytest.mark.parametrize("direction", ["driver->hand", "hand->driver"])
def test_a_burst_arrives_as_its_frames_in_order_between_single_frames(paths, buses, direction):
    src, dst = connected_ends(paths, buses, direction)
    src.send(FRAMES[0])
    src.send_burst(FRAMES[1:5])  # one packet, one wake-up of the receiver
    src.send(FRAMES[5])
    got = recv_n(dst, len(FRAMES))
    assert len(got) == len(FRAMES)
    for g, s in zip(got, FRAMES, strict=True):
        assert_same_frame(g, s)
    assert dst.recv(timeout=0.05) is None and src.frames_dropped == 0
    with pytest.raises(ValueError, match="a burst is 1 to 16 frames"):
        src.send_burst([])
    with pytest.raises(ValueError, match="a burst is 1 to 16 frames"):
        src.send_burst(FRAMES * 3)


def test_a_burst_without_a_peer_is_dropped_and_counted_per_frame(paths, buses):
    _, hand_path = paths
    hand = buses(hand_path)
    hand.send_burst(FRAMES[:4])
    assert hand.frames_dropped == 4


def test_a_frame_without_timestamp_gets_the_send_time(paths, buses):
    drv_path, hand_path = paths
    hand = buses(hand_path)
    drv = buses(drv_path, peer=hand_path)
    before = time.time()
    drv.send(can.Message(arbitration_id=0x100, data=b"", is_extended_id=False))
    (got,) = recv_n(hand, 1)
    assert before <= got.timestamp <= time.time()


def test_listening_end_accepts_a_restarted_driver(paths, buses):
    drv_path, hand_path = paths
    hand = buses(hand_path)
    first = CanLinkBus(drv_path, peer=hand_path)
    first.send(can.Message(arbitration_id=0x101, data=b"\x01", is_extended_id=False))
    first.shutdown()  # the driver process exits
    (got,) = recv_n(hand, 1)
    assert got.arbitration_id == 0x101
    assert hand.recv(timeout=0.2) is None  # end of that link: no error at the hand's end
    second = buses(drv_path, peer=hand_path)
    second.send(can.Message(arbitration_id=0x102, data=b"\x02", is_extended_id=False))
    (got,) = recv_n(hand, 1)
    assert got.arbitration_id == 0x102
    hand.send(can.Message(arbitration_id=0x180, data=bytes(8), is_extended_id=False))
    (back,) = recv_n(second, 1)
    assert back.arbitration_id == 0x180


def test_frames_sent_before_close_arrive_even_with_frames_left_unread(paths, buses):
    """A driver that closes while position frames wait for it unread must still deliver its shut-down frames."""
    drv_path, hand_path = paths
    hand = buses(hand_path)
    drv = CanLinkBus(drv_path, peer=hand_path)
    assert hand.recv(timeout=0.5) is None  # accept
    for _ in range(5):
        hand.send(can.Message(arbitration_id=0x10C, data=bytes(8), is_extended_id=False))
    drv.send(can.Message(arbitration_id=0x204, data=bytes(6), is_extended_id=False))
    drv.send(can.Message(arbitration_id=0x104, data=b"", is_extended_id=False))
    drv.shutdown()  # five frames of the hand's never read
    hand.send(can.Message(arbitration_id=0x10C, data=bytes(8), is_extended_id=False))  # to a closed peer
    got = recv_n(hand, 2, timeout=5.0)
    assert [m.arbitration_id for m in got] == [0x204, 0x104]
    assert hand.frames_dropped >= 1


def test_send_without_peer_drops_and_counts_without_blocking(paths, buses):
    _, hand_path = paths
    hand = buses(hand_path)
    t0 = time.monotonic()
    for _ in range(10):
        hand.send(can.Message(arbitration_id=0x100, data=b"", is_extended_id=False))
    assert time.monotonic() - t0 < 5.0  # bounded: never waits for a peer
    assert hand.frames_dropped == 10


def test_send_to_a_full_queue_drops_and_counts_without_blocking(paths, buses):
    drv_path, hand_path = paths
    hand = buses(hand_path)
    drv = buses(drv_path, peer=hand_path)
    n_sent = 0
    slowest = 0.0
    # Nobody reads the hand's end: the kernel queue fills, then every further send is a bounded wait and a drop.
    while drv.frames_dropped < 20:
        t0 = time.monotonic()
        drv.send(can.Message(arbitration_id=n_sent & 0x7FF, data=n_sent.to_bytes(4, "little"), is_extended_id=False))
        slowest = max(slowest, time.monotonic() - t0)
        n_sent += 1
        assert n_sent < 100_000, "the queue never filled"
    assert slowest < 2.0  # send_wait_s is 5 ms; generous for a loaded machine
    queued = n_sent - drv.frames_dropped
    assert queued > 0
    got = recv_n(hand, queued, timeout=10.0)
    assert hand.recv(timeout=0.05) is None
    # Exactly the frames that were not counted as dropped arrived, in order (the drops were the last ones).
    assert [int.from_bytes(bytes(m.data), "little") for m in got] == list(range(queued))


def test_a_reader_frees_the_queue_for_further_sends(paths, buses):
    drv_path, hand_path = paths
    hand = buses(hand_path)
    drv = buses(drv_path, peer=hand_path, send_wait_s=0.0)
    while drv.frames_dropped == 0:
        drv.send(can.Message(arbitration_id=0x1, data=b"\x00", is_extended_id=False))
    dropped = drv.frames_dropped
    assert hand.recv(timeout=1.0) is not None
    drv.send(can.Message(arbitration_id=0x2, data=b"\x01", is_extended_id=False))
    assert drv.frames_dropped == dropped


def test_connecting_end_raises_when_the_listening_end_closes(paths, buses):
    drv_path, hand_path = paths
    hand = CanLinkBus(hand_path)
    drv = buses(drv_path, peer=hand_path)
    drv.send(can.Message(arbitration_id=0x100, data=b"", is_extended_id=False))
    assert recv_n(hand, 1)
    hand.send(can.Message(arbitration_id=0x180, data=bytes(8), is_extended_id=False))
    hand.shutdown()  # the simulated hand went away
    got = drv.recv(timeout=2.0)  # a frame sent before the close still arrives
    assert got is not None and got.arbitration_id == 0x180
    with pytest.raises(can.CanOperationError, match="closed"):
        drv.recv(timeout=2.0)


def test_connecting_send_raises_when_the_listening_end_is_gone(paths, buses):
    drv_path, hand_path = paths
    hand = CanLinkBus(hand_path)
    drv = buses(drv_path, peer=hand_path)
    assert hand.recv(timeout=0.5) is None
    hand.shutdown()
    with pytest.raises(can.CanOperationError):
        # The kernel may take one send to notice; never more than a few.
        for _ in range(10):
            drv.send(can.Message(arbitration_id=0x100, data=b"", is_extended_id=False))


def test_connect_to_nothing_is_a_clear_init_error(paths, monkeypatch):
    drv_path, hand_path = paths
    monkeypatch.setattr(can_link, "_CONNECT_TIMEOUT_S", 0.2)
    with pytest.raises(can.CanInitializationError, match="hand.sock"):
        CanLinkBus(drv_path, peer=hand_path)


def test_listening_end_replaces_a_stale_socket_file(paths, buses):
    _, hand_path = paths
    with open(hand_path, "w"):
        pass  # what a killed hand process leaves behind
    hand = buses(hand_path)
    assert hand.recv(timeout=0.05) is None


def test_can_bus_builds_the_link_by_interface_name(paths):
    drv_path, hand_path = paths
    hand = can.Bus(interface="tasa_link", channel=hand_path)
    drv = can.Bus(interface="tasa_link", channel=drv_path, peer=hand_path)
    try:
        assert isinstance(hand, CanLinkBus) and isinstance(drv, CanLinkBus)
        assert "hand.sock" in drv.channel_info
        drv.send(can.Message(arbitration_id=0x204, data=bytes([3, 0, 0, 0, 0, 0]), is_extended_id=False))
        (got,) = recv_n(hand, 1)
        assert bytes(got.data) == bytes([3, 0, 0, 0, 0, 0])
    finally:
        drv.shutdown()
        hand.shutdown()


def test_recv_timeout_is_honoured_while_idle(paths, buses):
    drv_path, hand_path = paths
    hand = buses(hand_path)
    buses(drv_path, peer=hand_path)
    done = threading.Event()
    result = []

    def reader():
        result.append(hand.recv(timeout=0.2))
        done.set()

    t = threading.Thread(target=reader, name="link-test-reader", daemon=True)
    t.start()
    assert done.wait(10.0), "recv with a timeout never returned"
    t.join(timeout=5.0)
    assert result == [None]
