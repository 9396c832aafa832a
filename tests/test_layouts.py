"""Tests of osil.stacking.world.layouts: parsing, stages, equivalence, universe and split."""

from __future__ import annotations

import itertools
from math import comb

import pytest

from osil.stacking.world import layouts as L
from osil.stacking.world.layouts import (
    MAX_BLOCKS,
    MIN_BLOCKS,
    TEST_STAGE_COUNTS,
    TRAIN_STAGE_COUNTS,
    Layout,
    LayoutError,
    stage_counts_table,
    task_universe,
    train_test_split,
)

# Table 6 of the paper, in its order.
TABLE6 = (
    "abcd", "abdc", "acbd", "acdb", "adbc", "adcb", "bacd", "badc", "bcad", "bcda", "bdac",
    "bdca", "cabd", "cadb", "cbad", "cbda", "cdab", "cdba", "dabc", "dacb", "dbac", "dbca",
    "dcab", "dcba",
)


# ---------------------------------------------------------------- parsing, valid strings
def test_parse_paper_example_stages_support():
    lay = Layout.parse("ab cde fg hij")
    assert lay.towers == ("ab", "cde", "fg", "hij")
    assert lay.num_blocks == 10 and lay.num_stages == 6
    a, b, c, d, e, f, g, h, i, j = range(10)
    assert lay.stages == ((a, b), (d, e), (c, d), (f, g), (i, j), (h, i))
    assert lay.support == (b, None, d, e, None, g, None, i, j, None)
    assert lay.tower_of == (0, 0, 1, 1, 1, 2, 2, 3, 3, 3)
    assert lay.height_of == (1, 0, 2, 1, 0, 1, 0, 2, 1, 0)
    assert str(lay) == "ab cde fg hij"


def test_parse_brief_example_and_stages_after():
    lay = Layout.parse("ab cde")
    assert lay.stages == ((0, 1), (3, 4), (2, 3))
    assert lay.stages_after(0) == ()
    assert lay.stages_after(2) == ((0, 1), (3, 4))
    with pytest.raises(ValueError):
        lay.stages_after(4)


def test_single_tower_and_singletons():
    lay = Layout.parse("abcd")
    assert lay.stages == ((2, 3), (1, 2), (0, 1))
    assert lay.support == (1, 2, 3, None)
    assert lay.height_of == (3, 2, 1, 0)
    one = Layout.parse("c ab")
    assert one.num_stages == 1 and one.stages == ((0, 1),)
    assert one.support == (1, None, None)
    assert one.tower_of == (1, 1, 0)


def test_whitespace_and_construction_forms():
    lay = Layout.parse("  ab \t  cd\n")
    assert str(lay) == "ab cd"
    assert Layout(("ab", "cd")) == lay == Layout("ab cd") == Layout(["ab", "cd"])
    assert hash(Layout("ab cd")) == hash(lay)
    assert repr(lay) == "Layout('ab cd')"


def test_ten_blocks_ok():
    assert Layout.parse("abcdefghij").num_stages == 9


# ---------------------------------------------------------------- parsing, invalid strings
@pytest.mark.parametrize(
    ("text", "needles"),
    [
        ("", ["empty"]),
        ("    ", ["empty"]),
        ("aba", ["repeated", "'a'", "only once"]),
        ("abk", ["beyond", "'k'"]),
        ("aB", ["invalid character", "'B'", "lowercase"]),
        ("a1", ["invalid character", "'1'"]),
        ("ab,c", ["invalid character", "','"]),
        ("abcdefghijk", ["11 blocks", "at most 10", "remove 1"]),
        ("a", ["1 block", "at least 2"]),
        ("ac", ["missing 'b'", "a..b"]),
        ("ab de", ["missing 'c'"]),
        ("a b", ["no stacking", "'ab'"]),
        ("a b c", ["no stacking"]),
    ],
)
def test_invalid_strings(text, needles):
    with pytest.raises(LayoutError) as info:
        Layout.parse(text)
    msg = str(info.value)
    for needle in needles:
        assert needle in msg, (needle, msg)
    assert "e.g." in msg  # every message also says how to write a valid layout


def test_invalid_tower_tuples_via_post_init():
    with pytest.raises(LayoutError, match="empty tower"):
        Layout(("ab", ""))
    with pytest.raises(LayoutError, match="empty"):
        Layout(())
    with pytest.raises(LayoutError, match="repeated"):
        Layout(("ab", "a"))
    with pytest.raises(LayoutError, match="whitespace"):
        Layout(("ab c",))
    with pytest.raises(LayoutError):
        Layout.parse(12)  # type: ignore[arg-type]


@pytest.mark.parametrize("text", ["a" * 10_000, "ab " + "cd" * 3000, "ab1" * 2000,
                                  " ".join(["ab"] * 4000)])
def test_a_huge_bad_layout_is_quoted_short(text):
    """The message quotes at most 80 characters of the input, whatever its length, and still
    says what is wrong and how to write a layout."""
    with pytest.raises(LayoutError) as info:
        Layout.parse(text)
    msg = str(info.value)
    assert len(msg) < 700 and "..." in msg and "e.g." in msg, msg
    with pytest.raises(LayoutError) as info:
        Layout(tuple(text.split()) + ("a b",))
    assert len(str(info.value)) < 700


def test_layout_error_is_value_error():
    assert issubclass(LayoutError, ValueError)
    assert (MIN_BLOCKS, MAX_BLOCKS) == (2, 10)


# ---------------------------------------------------------------- equivalence
def test_canonical_relabels_by_first_appearance():
    assert str(Layout.parse("dcba").canonical()) == "abcd"
    assert str(Layout.parse("cd ab").canonical()) == "ab cd"
    assert str(Layout.parse("c ab").canonical()) == "a bc"
    assert str(Layout.parse("ec dba").canonical()) == "ab cde"
    assert Layout.parse("ab cde").is_canonical()
    assert not Layout.parse("ba").is_canonical()


def test_permutations_of_abcd_are_table6():
    perms = Layout.parse("abcd").permutations()
    strings = [str(p) for p in perms]
    assert len(strings) == 24 == len(set(strings))
    assert strings == sorted(TABLE6)
    assert all(str(p.canonical()) == "abcd" for p in perms)


def test_permutations_keep_shape_and_class():
    lay = Layout.parse("ab c")
    perms = lay.permutations()
    assert len(perms) == 6
    assert {p.heights for p in perms} == {(2, 1)}
    assert {p.canonical() for p in perms} == {lay}


# ---------------------------------------------------------------- universe
@pytest.mark.parametrize("n", range(2, 11))
def test_universe_counts_are_compositions(n):
    classes = task_universe(n, n)
    assert len(classes) == 2 ** (n - 1) - 1
    assert all(c.num_blocks == n and c.is_canonical() for c in classes)
    assert len({c.heights for c in classes}) == len(classes)


def test_universe_totals_and_stage_table():
    universe = task_universe()
    assert len(universe) == sum(2 ** (n - 1) - 1 for n in range(2, 11)) == 1013
    assert len(set(universe)) == 1013
    assert universe == sorted(universe, key=lambda lay: lay.sort_key)
    # C(10, s + 1) classes with s stages (see the module docstring).
    assert stage_counts_table(universe) == {s: comb(10, s + 1) for s in range(1, 10)}


def test_one_stage_classes_are_one_pair_plus_singletons():
    ones = [lay for lay in task_universe() if lay.num_stages == 1]
    assert len(ones) == 45
    assert all(max(lay.heights) == 2 and sum(lay.heights) - 2 == lay.num_towers - 1
               for lay in ones)
    assert {"ab", "ab c", "a bc", "a b c d e f g h ij"} <= {str(x) for x in ones}


def test_universe_equals_canonical_classes_by_brute_force():
    # Canonicalising every labelled layout of up to 4 blocks gives exactly the universe.
    seen = set()
    for n in range(2, 5):
        for heights in {c.heights for c in task_universe(n, n)}:
            for perm in itertools.permutations(L.LETTERS[:n]):
                word, towers, k = "".join(perm), [], 0
                for h in heights:
                    towers.append(word[k : k + h])
                    k += h
                seen.add(Layout(tuple(towers)).canonical())
    assert seen == set(task_universe(2, 4))


# ---------------------------------------------------------------- split
def test_split_sizes_stage_sets_and_disjointness():
    train, test = train_test_split(0)
    assert len(train) == 140 and len(test) == 43
    assert set(stage_counts_table(train)) == {1, 2, 3, 4, 5, 6, 7}
    assert set(stage_counts_table(test)) == {2, 4, 5, 6, 7, 8}
    assert stage_counts_table(train) == TRAIN_STAGE_COUNTS
    assert stage_counts_table(test) == TEST_STAGE_COUNTS
    assert not set(train) & set(test)
    assert len(set(train)) == 140 and len(set(test)) == 43
    universe = set(task_universe())
    assert set(train) <= universe and set(test) <= universe
    assert all(2 <= lay.num_blocks <= 10 for lay in train + test)


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_split_forced_layouts(seed):
    train, test = train_test_split(seed)
    assert Layout.parse("abcd") in train
    assert Layout.parse("ab cde fg hij") in test


def test_split_deterministic_and_seed_dependent():
    assert train_test_split(3) == train_test_split(3)
    assert train_test_split(0) != train_test_split(1)
    assert set(train_test_split(0)[1]) != set(train_test_split(1)[1])


def test_default_split_and_lazy_attributes():
    train, test = L.default_split()
    assert (list(train), list(test)) == train_test_split(0)
    assert L.TRAIN_LAYOUTS == train and L.TEST_LAYOUTS == test
    assert L.default_train_layouts() is train
    with pytest.raises(AttributeError):
        _ = L.NO_SUCH_THING
