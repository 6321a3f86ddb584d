"""``release_memory`` freezes what survives a collection (so that a compare job's collection scans only its own
objects); nothing may leak for it: garbage made after the freeze is collected by the next call, and garbage among
the frozen objects by the next full call."""

import weakref

from velheal.pipelines.compare import release_memory


class Node:
    pass


def _cycle():
    a, b = Node(), Node()
    a.other, b.other = b, a
    return a


def test_a_cycle_made_after_the_freeze_is_collected_by_the_next_call():
    release_memory(full=True)
    probe = weakref.ref(_cycle())  # unreachable at once, kept alive by its cycle only
    assert probe() is not None
    release_memory()
    assert probe() is None


def test_a_frozen_object_that_becomes_garbage_is_collected_by_a_full_call():
    kept = [_cycle()]
    probe = weakref.ref(kept[0])
    release_memory()  # the cycle is alive: frozen
    kept.clear()
    release_memory()
    assert probe() is not None  # frozen objects are not scanned by a plain call...
    release_memory(full=True)
    assert probe() is None  # ...and a full call takes them back
