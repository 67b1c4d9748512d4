"""Tools that read bus bytes without a node shell (the recorder's header peek) stay bounded under forged headers."""

from __future__ import annotations

from nodes.recorder import KeyStats, SeqTracker


def test_seq_tracker_forgets_the_oldest_publisher_beyond_its_bound():
    t, st = SeqTracker(), KeyStats()
    t.observe("k", "real", 1, 0, st)
    for gen in range(10_000):  # forged headers, each a new "publisher"
        t.observe("k", "x" * 10_000, gen, 0, st)
        t.observe("k", ["not", "a", "string"], gen, 0, st)
    assert len(t.last["k"]) <= SeqTracker.MAX_PUBLISHERS
    assert all(len(src) <= 256 for src, _ in t.last["k"])
    assert st.generations == 20_001  # each counted, none kept beyond the bound
