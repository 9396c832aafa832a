"""Block-stacking layouts: parsing, stages, the task universe and the train/test split.

Layout strings (paper section 3.2)
----------------------------------
A layout is written as whitespace-separated words.  Each word is one tower, listed **top
block first**: ``ab`` means block ``a`` sits on block ``b``, which sits on the table.
``ab cde fg hij`` has the towers ``ab``, ``cde``, ``fg`` and ``hij``.  A one-letter word is
a block that stays on the table.  Blocks are labelled ``a`` .. ``j``; block index ``i``
corresponds to the letter ``chr(ord('a') + i)``.  A layout with ``n`` blocks must use
exactly the letters ``a`` .. ``chr(ord('a') + n - 1)``, each once, so that the environment
can create ``n`` blocks labelled in order.  ``n`` is between :data:`MIN_BLOCKS` and
:data:`MAX_BLOCKS` and the layout must contain at least one stacking.

A *stage* is one stacking operation (one block put on another).  The demonstrator builds
the towers left to right and each tower bottom-up, so for ``ab cde`` the stages are
``(a, b)``, ``(d, e)``, ``(c, d)`` -- as block indices ``(0, 1), (3, 4), (2, 3)``.

Task universe
-------------
A task is a labelled layout.  Two layouts are *equivalent* if a bijection of block labels
maps one onto the other (as strings, i.e. tower by tower in the written order).  The tower
order is part of the task because it is the order in which the demonstrator builds the
towers, and so what the demonstration shows.  Every class therefore contains exactly one
layout whose letters appear in alphabetical order when the string is read left to right
(:meth:`Layout.canonical`); that layout is the class representative.  The classes with
``n`` blocks correspond one-to-one to the *compositions* of ``n`` (ordered tuples of tower
heights summing to ``n``) with at least one part ``>= 2``: there are ``2**(n-1) - 1`` of
them, 1013 in total for ``n = 2..10``.

A class with ``n`` blocks in ``k`` towers has ``n - k`` stages, so the number of classes
with ``s`` stages is ``sum_{n=s+1}^{10} C(n-1, s) = C(10, s+1)``:

====== === === === === === === === === ===
stages   1   2   3   4   5   6   7   8   9
------ --- --- --- --- --- --- --- --- ---
classes 45 120 210 252 210 120  45  10   1
====== === === === === === === === === ===

The 45 one-stage classes are the layouts made of one two-block tower and ``n - 2`` single
blocks, for ``n = 2..10`` (``n - 1`` placements of the tower each): ``ab``; ``ab c``,
``a bc``; ``ab c d``, ``a bc d``, ``a b cd``; ... ; ``a b c d e f g h ij``.

(Under a coarser equivalence that ignores the written tower order -- comparing only the
goal configurations -- the classes would be the integer partitions of ``n`` instead; we
keep the order because the demonstrations differ.)

Train/test split (paper section 5)
----------------------------------
The paper uses 140 training tasks with 1-7 stages and 43 test tasks with 2, 4, 5, 6, 7 or 8
stages, one task per equivalence class.  The paper does not give the per-stage numbers; we
use :data:`TRAIN_STAGE_COUNTS` and :data:`TEST_STAGE_COUNTS` (every stage count of each
set is covered, the extremes a bit thinner since there are few 1-, 7- and 8-stage classes)
and draw the classes uniformly within each stage count with
``numpy.random.default_rng(seed)``.  ``abcd`` (:data:`FORCED_TRAIN`, Table 6 evaluates its
24 permutations as a *training* task) is always in the training set and
``ab cde fg hij`` (:data:`FORCED_TEST`, the task of Figures 4, 10 and 11, shown "in a new
initialization" and best read as an unseen task) is always in the test set.
"""

from __future__ import annotations

import functools
import itertools
import string
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from osil.validate import short_repr as _short

MAX_BLOCKS = 10  # the paper's tasks use between 2 and 10 blocks (section 5)
MIN_BLOCKS = 2  # a stacking needs at least two blocks
LETTERS = string.ascii_lowercase[:MAX_BLOCKS]  # "abcdefghij": block i <-> LETTERS[i]

# Per-stage-count number of tasks of the split (paper: 140 train tasks with 1..7 stages, 43
# test tasks with 2, 4, 5, 6, 7, 8 stages).  The middle stage counts get the most tasks since
# they have the most classes (see the table in the module docstring) and are where the
# success rate changes fastest; 1 and 7 stages have 45 classes each, 8 stages only 10.
TRAIN_STAGE_COUNTS: dict[int, int] = {1: 10, 2: 20, 3: 25, 4: 25, 5: 25, 6: 20, 7: 15}
TEST_STAGE_COUNTS: dict[int, int] = {2: 6, 4: 8, 5: 9, 6: 9, 7: 8, 8: 3}
NUM_TRAIN_TASKS = 140  # paper section 5
NUM_TEST_TASKS = 43  # paper section 5
assert sum(TRAIN_STAGE_COUNTS.values()) == NUM_TRAIN_TASKS
assert sum(TEST_STAGE_COUNTS.values()) == NUM_TEST_TASKS

# Layouts that must land in a given side of the split regardless of the seed.
FORCED_TRAIN: tuple[str, ...] = ("abcd",)  # Table 6 / appendix B.2: a training task
FORCED_TEST: tuple[str, ...] = ("ab cde fg hij",)  # Figures 4, 10, 11: a new task

_FIX_HINT = (
    "Write towers top block first, separated by spaces, using the first n lowercase "
    "letters a, b, c, ... once each, e.g. 'ab cde' or 'abcd'."
)


class LayoutError(ValueError):
    """An invalid layout string or tower tuple; the message says what is wrong and how to fix it."""


def block_letter(index: int) -> str:
    """Letter of block ``index`` (0 -> 'a')."""
    if not 0 <= index < MAX_BLOCKS:
        raise ValueError(f"block index {index} out of range 0..{MAX_BLOCKS - 1}")
    return LETTERS[index]


def block_index(letter: str) -> int:
    """Index of block ``letter`` ('a' -> 0)."""
    if len(letter) != 1 or letter not in LETTERS:
        raise ValueError(f"{letter!r} is not a block letter a..{LETTERS[-1]}")
    return LETTERS.index(letter)


def _problems(towers: Sequence[str]) -> list[str]:
    """Every problem of a tower tuple, each phrased as 'what is wrong -- how to fix it'."""
    if len(towers) == 0 or all(t == "" for t in towers):
        return ["the layout is empty -- give at least one tower of two or more blocks"]
    problems: list[str] = []
    if any(t == "" for t in towers):
        problems.append("it contains an empty tower -- remove the empty entries")
    text = "".join(towers)
    bad = sorted({c for c in text if not ("a" <= c <= "z")})
    if bad:
        what = ", ".join(repr(c) for c in bad)
        problems.append(
            f"invalid character(s) {what} -- blocks are lowercase letters a..{LETTERS[-1]} "
            "(no uppercase, digits or punctuation; separate towers with spaces)"
        )
    letters = [c for c in text if "a" <= c <= "z"]
    if len(letters) > MAX_BLOCKS:
        problems.append(
            f"it has {len(letters)} blocks but at most {MAX_BLOCKS} are allowed -- "
            f"remove {len(letters) - MAX_BLOCKS} block(s)"
        )
    beyond = sorted({c for c in letters if c > LETTERS[-1]})
    if beyond:
        what = ", ".join(repr(c) for c in beyond)
        problems.append(
            f"letter(s) {what} beyond {LETTERS[-1]!r} -- only the {MAX_BLOCKS} blocks "
            f"a..{LETTERS[-1]} exist; relabel"
        )
    repeated = sorted(c for c, k in Counter(letters).items() if k > 1)
    if repeated:
        what = ", ".join(repr(c) for c in repeated)
        problems.append(f"block(s) {what} repeated -- each block may appear only once")
    if problems:
        return problems
    n = len(letters)
    if n < MIN_BLOCKS:
        problems.append(
            f"it has {n} block(s) but at least {MIN_BLOCKS} are needed -- add a block to "
            "stack on"
        )
    missing = [c for c in LETTERS[:n] if c not in letters]
    if missing:
        what = ", ".join(repr(c) for c in missing)
        needed = "'a'" if n == 1 else f"a..{LETTERS[n - 1]}"
        problems.append(
            f"the letters are not contiguous from 'a': missing {what} -- a layout with {n} "
            f"block(s) must use exactly {needed}; relabel"
        )
    if all(len(t) == 1 for t in towers):
        problems.append(
            "it has no stacking (every tower is a single block) -- join at least two "
            "letters into one word, e.g. 'ab'"
        )
    return problems


@dataclass(frozen=True, repr=False)
class Layout:
    """A goal layout: towers left to right, each written top block first.

    ``Layout(("ab", "cde"))``, ``Layout("ab cde")`` and ``Layout.parse("ab cde")`` are the
    same layout.  Construction validates and raises :class:`LayoutError` on bad input.
    """

    towers: tuple[str, ...]

    def __post_init__(self) -> None:
        towers = self.towers
        if isinstance(towers, str):
            towers = tuple(towers.split())
        elif isinstance(towers, Iterable):
            towers = tuple(towers)
        else:
            raise LayoutError(
                f"expected a layout string or a tuple of tower strings, got "
                f"{type(towers).__name__} -- {_FIX_HINT}"
            )
        if not all(isinstance(t, str) for t in towers):
            raise LayoutError(f"every tower must be a string, got {_short(towers)} -- "
                              f"{_FIX_HINT}")
        if any(any(c.isspace() for c in t) for t in towers):
            raise LayoutError(
                f"a tower contains whitespace in {_short(towers)} -- pass one word per tower, or "
                "use Layout.parse on the whole string"
            )
        problems = _problems(towers)
        if problems:
            shown = _short(" ".join(towers))
            raise LayoutError(f"invalid layout {shown}: " + "; ".join(problems) + ". "
                              + _FIX_HINT)
        object.__setattr__(self, "towers", towers)

    @classmethod
    def parse(cls, s: str) -> Layout:
        """Parse a layout string such as ``"ab cde fg hij"`` (any whitespace separates)."""
        if not isinstance(s, str):
            raise LayoutError(f"expected a layout string, got {type(s).__name__} -- {_FIX_HINT}")
        if not s.strip():
            raise LayoutError(
                f"invalid layout {_short(s)}: the layout is empty -- give at least one tower of "
                f"two or more blocks. {_FIX_HINT}"
            )
        return cls(tuple(s.split()))

    # ------------------------------------------------------------------ basic views
    def __str__(self) -> str:
        return " ".join(self.towers)

    def __repr__(self) -> str:
        return f"Layout({str(self)!r})"

    @property
    def num_blocks(self) -> int:
        return sum(len(t) for t in self.towers)

    @property
    def num_towers(self) -> int:
        return len(self.towers)

    @property
    def num_stages(self) -> int:
        """Number of stackings, ``sum(len(tower) - 1)``."""
        return sum(len(t) - 1 for t in self.towers)

    @property
    def heights(self) -> tuple[int, ...]:
        """Tower heights left to right (the composition of ``num_blocks``)."""
        return tuple(len(t) for t in self.towers)

    @property
    def stages(self) -> tuple[tuple[int, int], ...]:
        """``(source, target)`` block indices in the demonstrator's order.

        Towers left to right, each tower bottom-up: for ``ab cde`` this is
        ``((0, 1), (3, 4), (2, 3))``.
        """
        out: list[tuple[int, int]] = []
        for tower in self.towers:
            for level in range(len(tower) - 1, 0, -1):  # tower[-1] is the bottom block
                out.append((block_index(tower[level - 1]), block_index(tower[level])))
        return tuple(out)

    def stages_after(self, k: int) -> tuple[tuple[int, int], ...]:
        """The first ``k`` stages (what is stacked after ``k`` completed stages)."""
        if not 0 <= k <= self.num_stages:
            raise ValueError(f"k={k} must be between 0 and num_stages={self.num_stages}")
        return self.stages[:k]

    @property
    def support(self) -> tuple[int | None, ...]:
        """Per block, the index of the block it rests on in the goal (``None`` = table)."""
        out: list[int | None] = [None] * self.num_blocks
        for tower in self.towers:
            for upper, lower in itertools.pairwise(tower):
                out[block_index(upper)] = block_index(lower)
        return tuple(out)

    @property
    def tower_of(self) -> tuple[int, ...]:
        """Per block, the index of its tower (left to right)."""
        out = [0] * self.num_blocks
        for t, tower in enumerate(self.towers):
            for c in tower:
                out[block_index(c)] = t
        return tuple(out)

    @property
    def height_of(self) -> tuple[int, ...]:
        """Per block, its level in its tower (0 = on the table)."""
        out = [0] * self.num_blocks
        for tower in self.towers:
            for level, c in enumerate(reversed(tower)):
                out[block_index(c)] = level
        return tuple(out)

    @property
    def sort_key(self) -> tuple[int, int, tuple[int, ...], str]:
        """Deterministic order: stages, blocks, tower heights, then the string."""
        return (self.num_stages, self.num_blocks, self.heights, str(self))

    # ------------------------------------------------------------------ equivalence
    def relabel(self, mapping: Sequence[int]) -> Layout:
        """Apply the block permutation ``i -> mapping[i]``."""
        if sorted(mapping) != list(range(self.num_blocks)):
            raise ValueError(
                f"mapping {mapping!r} is not a permutation of 0..{self.num_blocks - 1}"
            )
        return Layout(tuple("".join(LETTERS[mapping[block_index(c)]] for c in t)
                            for t in self.towers))

    def canonical(self) -> Layout:
        """The class representative: letters relabelled in order of first appearance."""
        order = [block_index(c) for c in "".join(self.towers)]
        mapping = [0] * self.num_blocks
        for new, old in enumerate(order):
            mapping[old] = new
        return self.relabel(mapping)

    def is_canonical(self) -> bool:
        return "".join(self.towers) == LETTERS[: self.num_blocks]

    def permutations(self) -> list[Layout]:
        """All distinct relabellings, sorted by string (``n!`` of them: keep ``n`` small).

        For ``abcd`` these are the 24 tasks of Table 6.
        """
        shape = self.heights
        out = set()
        for perm in itertools.permutations(LETTERS[: self.num_blocks]):
            word = "".join(perm)
            towers, start = [], 0
            for h in shape:
                towers.append(word[start : start + h])
                start += h
            out.add(" ".join(towers))
        return [Layout.parse(s) for s in sorted(out)]


# ---------------------------------------------------------------------- task universe
def _compositions(n: int) -> list[tuple[int, ...]]:
    """All compositions of ``n`` (ordered tuples of positive parts summing to ``n``)."""
    out = []
    for cuts in range(2 ** (n - 1)):
        parts, run = [], 1
        for i in range(n - 1):
            if cuts >> i & 1:
                parts.append(run)
                run = 1
            else:
                run += 1
        parts.append(run)
        out.append(tuple(parts))
    return out


def layout_from_heights(heights: Sequence[int]) -> Layout:
    """The canonical layout with the given tower heights, e.g. ``(2, 3) -> 'ab cde'``."""
    towers, start = [], 0
    for h in heights:
        towers.append(LETTERS[start : start + h])
        start += h
    return Layout(tuple(towers))


def task_universe(min_blocks: int = MIN_BLOCKS, max_blocks: int = MAX_BLOCKS) -> list[Layout]:
    """One canonical layout per equivalence class with ``min_blocks..max_blocks`` blocks.

    Sorted by :attr:`Layout.sort_key` (stages, blocks, tower heights, string).
    """
    if not MIN_BLOCKS <= min_blocks <= max_blocks <= MAX_BLOCKS:
        raise ValueError(
            f"need {MIN_BLOCKS} <= min_blocks <= max_blocks <= {MAX_BLOCKS}, "
            f"got {min_blocks}, {max_blocks}"
        )
    out = [
        layout_from_heights(c)
        for n in range(min_blocks, max_blocks + 1)
        for c in _compositions(n)
        if max(c) >= 2
    ]
    return sorted(out, key=lambda lay: lay.sort_key)


def stage_counts_table(layouts: Iterable[Layout]) -> dict[int, int]:
    """``{num_stages: number of layouts}``, keys sorted."""
    counts = Counter(lay.num_stages for lay in layouts)
    return dict(sorted(counts.items()))


def train_test_split(seed: int = 0) -> tuple[list[Layout], list[Layout]]:
    """140 training and 43 test classes (canonical layouts), disjoint, reproducible.

    Within each stage count the classes are shuffled with ``numpy.random.default_rng(seed)``
    (stage counts visited in increasing order); the forced layouts are placed first, then
    the test set takes its quota and the training set the next ones.  Both lists are sorted
    by :attr:`Layout.sort_key`.
    """
    rng = np.random.default_rng(seed)
    forced_train = [Layout.parse(s).canonical() for s in FORCED_TRAIN]
    forced_test = [Layout.parse(s).canonical() for s in FORCED_TEST]
    forced = set(forced_train) | set(forced_test)
    by_stage: dict[int, list[Layout]] = {}
    for lay in task_universe():
        by_stage.setdefault(lay.num_stages, []).append(lay)
    train: list[Layout] = []
    test: list[Layout] = []
    for s in sorted(set(TRAIN_STAGE_COUNTS) | set(TEST_STAGE_COUNTS)):
        f_train = [lay for lay in forced_train if lay.num_stages == s]
        f_test = [lay for lay in forced_test if lay.num_stages == s]
        n_train = TRAIN_STAGE_COUNTS.get(s, 0) - len(f_train)
        n_test = TEST_STAGE_COUNTS.get(s, 0) - len(f_test)
        if n_train < 0 or n_test < 0:
            raise ValueError(f"forced layouts exceed the quota for {s} stages")
        pool = [lay for lay in by_stage.get(s, []) if lay not in forced]
        if n_train + n_test > len(pool):
            raise ValueError(
                f"{s} stages: need {n_train + n_test} classes but only {len(pool)} exist"
            )
        order = rng.permutation(len(pool))
        test += f_test + [pool[i] for i in order[:n_test]]
        train += f_train + [pool[i] for i in order[n_test : n_test + n_train]]
    return sorted(train, key=lambda lay: lay.sort_key), sorted(test, key=lambda lay: lay.sort_key)


@functools.cache
def default_split() -> tuple[tuple[Layout, ...], tuple[Layout, ...]]:
    """The seed-0 split, computed once (immutable tuples)."""
    train, test = train_test_split(0)
    return tuple(train), tuple(test)


def default_train_layouts() -> tuple[Layout, ...]:
    """Training tasks of the default split."""
    return default_split()[0]


def default_test_layouts() -> tuple[Layout, ...]:
    """Test tasks of the default split (not named ``test_*`` so pytest never collects it)."""
    return default_split()[1]


def __getattr__(name: str) -> tuple[Layout, ...]:
    """Lazy module attributes ``TRAIN_LAYOUTS`` / ``TEST_LAYOUTS`` (the default split)."""
    if name == "TRAIN_LAYOUTS":
        return default_train_layouts()
    if name == "TEST_LAYOUTS":
        return default_test_layouts()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
