"""The sample board and the tick process: values cross processes intact, deadlines hold, faults end the run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from tasa_data.recorders.board import SampleBoard, SlotSpec
from tasa_data.recorders.sync import StreamSource
from tasa_data.recorders.tick_process import ProcessSynchronizer


def wait_for(fn, timeout=20.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = fn()
        if v:
            return v
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def board():
    b = SampleBoard([SlotSpec("a", (3,)), SlotSpec("img", (4, 5, 3), "uint8")])
    yield b
    b.close()


def board_stream(board, name, max_age_s=0.2, error_fn=None):
    spec = board.spec(name)

    def read():
        return board.read(name)

    src = {"kind": "board", "board": board.describe(), "slot": name, "shape": list(spec.shape), "dtype": spec.dtype}
    return StreamSource(name, read, max_age_s, error_fn, shm=src)


class Publisher:
    """Publishes slot 'a' = [n, ts_lo, 7] at ~200 Hz, so a reader can check a value matches its timestamp."""

    def __init__(self, board, period_s=0.005):
        self.board, self.period_s = board, period_s
        self.stop = threading.Event()
        self.paused = threading.Event()
        self.t = threading.Thread(target=self.run, daemon=True)

    def run(self):
        n = 0
        while not self.stop.wait(self.period_s):
            if self.paused.is_set():
                continue
            ts = time.monotonic_ns()
            n += 1
            self.board.publish("a", np.array([n, ts % 1_000_000, 7], dtype=np.float32), ts)
            self.board.publish("img", np.full((4, 5, 3), n % 256, dtype=np.uint8), ts)

    def __enter__(self):
        self.t.start()
        wait_for(lambda: self.board.read("a"), what="a first sample")
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.t.join()


def test_board_round_trip_attach_and_rejects_wrong_shape(board):
    assert board.read("a") is None
    assert board.publish("a", np.array([1, 2, 3], dtype=np.float32), 123)
    assert not board.publish("a", np.zeros(4), 124)
    assert board.rejected["a"] == 1 and board.published["a"] == 1
    other = SampleBoard.attach(board.describe())
    try:
        value, ts = other.read("a")
        assert ts == 123 and value.tolist() == [1, 2, 3]
        assert other.read("img") is None
    finally:
        other.close()
    with pytest.raises(KeyError, match="slots"):
        board.spec("nope")


def test_exact_frame_count_on_the_grid_with_values_matching_their_stamps(board, host_floor):
    ticks = []
    with Publisher(board):
        sync = ProcessSynchronizer([board_stream(board, "a"), board_stream(board, "img")], fps=50, on_tick=ticks.append)
        sync.start(40)
        assert sync.wait(30)
    if sync.fault is not None:  # the publisher thread starved past the stale bound
        host_floor.excuse("the run faulted", sync.fault)
    assert sync.fault is None
    assert [t.index for t in ticks] == list(range(40)) and sync.stats.ticks == 40
    assert [t.tick_ns - sync.t0_ns for t in ticks] == [k * sync.period_ns for k in range(40)]
    for t in ticks:
        assert t.taken_ns >= t.tick_ns
        a = t.values["a"]
        assert a[2] == 7 and a[1] == t.stamps["a"] % 1_000_000  # the value is the one its stamp belongs to
        assert t.stamps["a"] <= t.taken_ns
        assert t.values["img"].shape == (4, 5, 3)
    seqs = [t.values["a"][0] for t in ticks]
    assert seqs == sorted(seqs) and seqs[-1] > seqs[0]


def test_stale_stream_ends_the_run_with_its_name(board):
    with Publisher(board) as pub:
        sync = ProcessSynchronizer(
            [board_stream(board, "a", max_age_s=0.05), board_stream(board, "img", max_age_s=10)],
            fps=50,
            fault_after_s=0.2,
        )
        sync.start(None)
        time.sleep(0.2)
        pub.paused.set()
        assert sync.wait(30)
    assert sync.fault is not None and sync.fault.startswith("a stream stale")
    assert sync.stop_reason == "fault"


def test_stream_error_ends_the_run(board):
    err = []
    with Publisher(board):
        sync = ProcessSynchronizer(
            [board_stream(board, "a", error_fn=lambda: err[0] if err else None), board_stream(board, "img")], fps=50
        )
        sync.start(None)
        wait_for(lambda: sync.stats.ticks >= 3, what="3 ticks")
        err.append(RuntimeError("unplugged"))
        assert sync.wait(30)
    assert sync.fault == "a stream failed: unplugged"


def test_stop_ends_before_the_next_tick_and_keeps_what_was_ticked(board):
    ticks = []
    with Publisher(board):
        sync = ProcessSynchronizer([board_stream(board, "a"), board_stream(board, "img")], fps=20, on_tick=ticks.append)
        sync.start(1000)
        wait_for(lambda: len(ticks) >= 5, what="5 ticks")
        sync.stop("operator")
        assert sync.wait(30)
    assert sync.fault is None and sync.stop_reason == "operator"
    assert 5 <= len(ticks) < 1000 and len(ticks) == sync.stats.ticks


def test_a_recorder_that_falls_a_ring_behind_faults_instead_of_losing_frames(board):
    def slow(tick):
        time.sleep(0.2)

    with Publisher(board):
        sync = ProcessSynchronizer(
            [board_stream(board, "a"), board_stream(board, "img")], fps=100, on_tick=slow, ring_s=0.08
        )
        sync.start(500)
        assert sync.wait(60)
    assert sync.fault is not None and "behind the clock" in sync.fault and "frames lost" in sync.fault


def test_streams_without_a_shared_source_are_refused():
    s = StreamSource("x", lambda: None, 0.1)
    with pytest.raises(ValueError, match=r"\['x'\]"):
        ProcessSynchronizer([s])


def test_tick_process_exits_when_the_recorder_is_killed(tmp_path):
    script = textwrap.dedent(
        """
        import sys, time
        import numpy as np
        from tasa_data.recorders.board import SampleBoard, SlotSpec
        from tasa_data.recorders.sync import StreamSource
        from tasa_data.recorders.tick_process import ProcessSynchronizer
        b = SampleBoard([SlotSpec("a", (1,))])
        b.publish("a", np.zeros(1, dtype=np.float32), time.monotonic_ns())
        src = {"kind": "board", "board": b.describe(), "slot": "a", "shape": [1], "dtype": "float32"}
        sync = ProcessSynchronizer([StreamSource("a", lambda: b.read("a"), 1e6, shm=src)], fps=50)
        sync.start(None)
        print(sync._proc.pid, flush=True)
        time.sleep(600)
        """
    )
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        child = int(p.stdout.readline())
        os.kill(child, 0)  # running
        p.send_signal(signal.SIGKILL)
        p.wait(10)

        def gone():
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                return True
            # a zombie until init reaps it counts as gone
            with open(f"/proc/{child}/stat") as f:
                return f.read().split(") ")[1].startswith("Z")

        wait_for(gone, what="the tick process to exit")
    finally:
        if p.poll() is None:
            p.kill()


def test_a_reader_never_waits_for_a_write_in_progress(board):
    board.publish("a", np.array([1, 1, 1], dtype=np.float32), 10)
    board.publish("a", np.array([2, 2, 2], dtype=np.float32), 20)
    # A writer stopped halfway through the next write (its GIL taken away mid-copy, say): its buffer is odd.
    n = int(board._count["a"][0])
    board._heads["a"][(n + 1) & 1][0] += 1
    value, ts = board.read("a")
    assert ts == 20 and value.tolist() == [2, 2, 2]
    board._heads["a"][(n + 1) & 1][0] -= 1  # (undo)
    # A reader that saw count 3, then two more writes started (4 done, 5 halfway through 3's buffer):
    # it sees its buffer odd and takes the other, complete one (write 4), without waiting.
    board.publish("a", np.array([3, 3, 3], dtype=np.float32), 30)
    board.publish("a", np.array([4, 4, 4], dtype=np.float32), 40)
    board._heads["a"][1][0] += 1  # write 5 in progress in write 3's buffer
    board._count["a"][0] = 3  # what the reader saw first
    value, ts = board.read("a")
    assert ts == 40 and value.tolist() == [4, 4, 4]


def test_values_are_never_torn_under_a_concurrent_writer(board):
    stop = threading.Event()

    def write():
        n = 0
        while not stop.is_set():
            n += 1
            board.publish("img", np.full((4, 5, 3), n % 251, dtype=np.uint8), n)

    t = threading.Thread(target=write, daemon=True)
    t.start()
    try:
        wait_for(lambda: board.read("img"), what="a first frame")
        other = SampleBoard.attach(board.describe())
        end = time.monotonic() + 0.5
        reads = 0
        while time.monotonic() < end:
            value, ts = other.read("img")
            assert np.all(value == ts % 251), "a value mixes two writes"
            reads += 1
        assert reads > 100
    finally:
        stop.set()
        t.join()


def test_publish_after_close_stores_nothing_and_an_unknown_slot_is_an_error():
    b = SampleBoard([SlotSpec("a", (1,))])
    with pytest.raises(KeyError, match="slots"):
        b.publish("nope", np.zeros(1), 1)
    b.close()
    assert b.publish("a", np.zeros(1, dtype=np.float32), 1) is False  # a driver thread racing disconnect
