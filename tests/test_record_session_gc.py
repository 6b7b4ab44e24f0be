"""The recorder keeps Python's full garbage collections out of episodes (they hold the GIL for ~0.1 s)."""

import gc
from types import SimpleNamespace

from tasa_data.recorders.session import RecordingSession, SessionSettings


def test_the_heap_is_collected_and_frozen_between_episodes():
    gc.unfreeze()
    garbage = []
    garbage.append(garbage)  # a reference cycle only the collector can free
    del garbage
    try:
        RecordingSession._settle_heap(SimpleNamespace(settings=SessionSettings()))
        frozen = gc.get_freeze_count()
        assert frozen > 0  # the episode's collections skip everything alive now
        assert gc.garbage == []
        # At the next episode boundary the old freeze is lifted first, so nothing stays frozen for two episodes.
        RecordingSession._settle_heap(SimpleNamespace(settings=SessionSettings()))
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()


def test_freeze_gc_false_leaves_the_collector_alone():
    gc.unfreeze()
    RecordingSession._settle_heap(SimpleNamespace(settings=SessionSettings(freeze_gc=False)))
    assert gc.get_freeze_count() == 0
