"""The recorder keeps Python's full garbage collections out of episodes and away from the devices' threads
(a full collection holds the GIL for 0.1-0.7 s with torch and lerobot loaded)."""

import gc
import weakref
from types import SimpleNamespace

from tasa_data.recorders.session import RecordingSession, SessionSettings


class _Node:
    pass


def _cycle() -> weakref.ref:
    a, b = _Node(), _Node()
    a.other, b.other = b, a  # a reference cycle only the collector can free
    return weakref.ref(a)


def test_an_episodes_cyclic_garbage_is_collected_at_the_next_boundary_and_the_heap_frozen():
    gc.unfreeze()
    session = SimpleNamespace(settings=SessionSettings())
    try:
        RecordingSession._settle_heap(session)  # the first boundary only freezes: no full collection
        frozen = gc.get_freeze_count()
        assert frozen > 0  # the episode's collections skip everything alive now
        gc.disable()  # so that only the boundary collects (an automatic young collection could do it first)
        try:
            during_episode = _cycle()
            survivor = [_Node()]  # allocated during the episode, still alive at the boundary
            assert during_episode() is not None
            RecordingSession._settle_heap(session)
            assert during_episode() is None  # collected at the boundary
        finally:
            gc.enable()
        # The survivors are frozen: out of the collector's generations. (The freeze count itself is not compared with
        # the first boundary's: frozen objects that other threads drop meanwhile are freed and leave it.)
        assert gc.get_freeze_count() > 0 and gc.garbage == []
        assert not any(o is survivor for o in gc.get_objects())
    finally:
        gc.unfreeze()


def test_freeze_gc_false_leaves_the_collector_alone():
    gc.unfreeze()
    RecordingSession._settle_heap(SimpleNamespace(settings=SessionSettings(freeze_gc=False)))
    assert gc.get_freeze_count() == 0
