"""TupleBuffer: stamp-based past-frame selection (10 and 20 Hz, skips, gaps, jumps back)."""

import pytest

from bevdiffloc_core.tuples import ADDED, RESET_BACKWARDS, RESET_GAP, TupleBuffer

MS = 1_000_000


def _feed(buf, stamps_ms):
    events = [buf.add(s * MS, f"f{s}") for s in stamps_ms]
    return events


def _stamps(sel):
    return None if sel is None else [e.stamp_ns // MS for e in sel]


def test_10hz_needs_five_scans_then_picks_exact_offsets():
    buf = TupleBuffer(spacing_s=0.2)
    seen = []
    for s in range(0, 1000, 100):
        buf.add(s * MS, f"f{s}")
        seen.append(_stamps(buf.select()))
    assert seen[:4] == [None] * 4
    assert seen[4] == [0, 200, 400]
    assert seen[9] == [500, 700, 900]
    assert buf.features() == ["f500", "f700", "f900"]


def test_20hz_same_spacing_picks_every_fourth_scan():
    buf = TupleBuffer(spacing_s=0.2)
    _feed(buf, range(0, 400, 50))
    assert buf.select() is None  # 8 scans span 0.35 s < 0.4 s
    buf.add(400 * MS, "f400")
    assert _stamps(buf.select()) == [0, 200, 400]
    _feed(buf, [450, 500])
    assert _stamps(buf.select()) == [100, 300, 500]


def test_skipped_scan_is_replaced_by_nearest_neighbour_older_on_tie():
    buf = TupleBuffer(spacing_s=0.2, tolerance_s=0.12)
    _feed(buf, [0, 100, 300, 400])  # 200 skipped by the node
    # Wants 0 and 200: 100 and 300 are both 100 ms from 200 -> the older one (100) wins.
    assert _stamps(buf.select()) == [0, 100, 400]


def test_jitter_within_tolerance_and_outside():
    buf = TupleBuffer(spacing_s=0.2, tolerance_s=0.03)
    _feed(buf, [0, 110, 230, 410])
    assert _stamps(buf.select()) == [0, 230, 410]
    buf2 = TupleBuffer(spacing_s=0.2, tolerance_s=0.03)
    _feed(buf2, [0, 150, 300])  # wants 100 (+-30): none -> incomplete
    assert buf2.select() is None


def test_picks_are_strictly_increasing_and_distinct():
    buf = TupleBuffer(spacing_s=0.2, tolerance_s=0.15)
    _feed(buf, [0, 250, 300])
    # Slot t-0.2=100 -> 0 or 250 (both in tolerance; 250 is 150 away, 0 is 100 away) -> 0 ... then the
    # oldest slot (t-0.4=-100) has nothing strictly older than 0 -> incomplete, never a repeat.
    assert buf.select() is None
    _feed(buf, [400])
    sel = _stamps(buf.select())
    assert sel == [0, 250, 400]
    assert sel == sorted(set(sel))


def test_jump_back_resets_and_starts_fresh_buffer():
    buf = TupleBuffer(spacing_s=0.2)
    _feed(buf, range(0, 600, 100))
    assert buf.select() is not None
    assert buf.add(100 * MS, "loop") == RESET_BACKWARDS
    assert len(buf) == 1 and buf.resets == 1
    assert buf.select() is None
    events = _feed(buf, [200, 300, 400, 500])
    assert events == [ADDED] * 4
    assert _stamps(buf.select()) == [100, 300, 500]
    assert buf.features()[0] == "loop"


def test_duplicate_stamp_counts_as_backwards():
    buf = TupleBuffer()
    buf.add(0, "a")
    assert buf.check(0) == RESET_BACKWARDS
    assert len(buf) == 1  # check() changes nothing
    assert buf.add(0, "b") == RESET_BACKWARDS
    assert [e.feature for e in buf.entries()] == ["b"]


def test_gap_resets():
    buf = TupleBuffer(spacing_s=0.2)  # default max gap = 0.4 + 0.05 s
    assert buf.max_gap_s == pytest.approx(0.45)
    _feed(buf, range(0, 500, 100))
    assert buf.add(1100 * MS, "after") == RESET_GAP
    assert len(buf) == 1
    assert buf.add(1200 * MS, "x") == ADDED
    custom = TupleBuffer(spacing_s=0.2, max_gap_s=2.0)
    _feed(custom, [0, 100])
    assert custom.add(1500 * MS, "y") == ADDED


def test_history_is_pruned_to_tuple_span():
    buf = TupleBuffer(spacing_s=0.2)
    _feed(buf, range(0, 10_000, 50))
    stamps = [e.stamp_ns // MS for e in buf.entries()]
    assert stamps[0] >= 9950 - 450 and stamps[-1] == 9950
    assert len(buf) == 10


def test_wanted_stamps_and_other_sizes():
    buf = TupleBuffer(spacing_s=0.1, size=2)
    assert buf.wanted_stamps(1000 * MS) == [900 * MS, 1000 * MS]
    _feed(buf, [0, 100])
    assert _stamps(buf.select()) == [0, 100]
    single = TupleBuffer(size=1)
    single.add(5, "only")
    assert single.features() == ["only"]


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"spacing_s": 0.0}, "spacing_s"),
        ({"size": 0}, "size"),
        ({"size": 2.5}, "size"),
        ({"tolerance_s": 0.0}, "tolerance_s"),
        ({"spacing_s": 0.2, "tolerance_s": 0.2}, "tolerance_s"),
        ({"max_gap_s": 0.0}, "max_gap_s"),
    ],
)
def test_bad_arguments_raise_naming_the_argument(kwargs, word):
    with pytest.raises(ValueError, match=word):
        TupleBuffer(**kwargs)


def test_default_tolerance_rejects_skipped_neighbour_at_10hz():
    buf = TupleBuffer(spacing_s=0.2)
    _feed(buf, [0, 100, 300, 400])  # 200 skipped: 100/300 are 0.1 s off, beyond 0.05 s
    assert buf.select() is None
    _feed(buf, [500, 600, 700, 800])
    assert _stamps(buf.select()) == [400, 600, 800]


def test_fallback_stands_in_for_a_skipped_scan_but_never_while_filling():
    buf = TupleBuffer(spacing_s=0.2, fallback_tolerance_s=0.1)
    _feed(buf, [0, 100, 200])
    assert buf.select() is None
    _feed(buf, [300])  # wants 100 and -100: nothing reaches back to -100, so no early tuple
    assert buf.select() is None
    _feed(buf, [400])
    assert _stamps(buf.select()) == [0, 200, 400] and buf.last_exact
    _feed(buf, [500, 700])  # 600 skipped by the node
    assert _stamps(buf.select()) == [300, 500, 700] and buf.last_exact
    _feed(buf, [800])  # wants 600 (skipped): 500 and 700 are 0.1 s off -> the older stands in
    assert _stamps(buf.select()) == [400, 500, 800] and not buf.last_exact
    _feed(buf, [900])
    assert _stamps(buf.select()) == [500, 700, 900] and buf.last_exact
    _feed(buf, [1000])  # wants 800 and 600: 600 missing -> 500 (0.1 s off, older of 500/700)
    assert _stamps(buf.select()) == [500, 800, 1000] and not buf.last_exact


def test_fallback_after_a_reset_waits_for_a_full_span_again():
    buf = TupleBuffer(spacing_s=0.2, fallback_tolerance_s=0.1)
    _feed(buf, range(0, 800, 100))
    buf.add(100 * MS, "loop")
    _feed(buf, [200, 300, 400])
    assert buf.select() is None  # 400 wants 200 and 0: 0 is before the fresh buffer
    _feed(buf, [500])
    assert _stamps(buf.select()) == [100, 300, 500] and buf.last_exact


def test_fallback_tolerance_is_validated():
    with pytest.raises(ValueError, match="fallback_tolerance_s"):
        TupleBuffer(spacing_s=0.2, fallback_tolerance_s=0.01)  # below tolerance_s
    with pytest.raises(ValueError, match="fallback_tolerance_s"):
        TupleBuffer(spacing_s=0.2, fallback_tolerance_s=0.2)
    assert TupleBuffer(fallback_tolerance_s=0.0).fallback_tolerance_s == 0.0
