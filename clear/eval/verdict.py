"""Tri-state verdicts: a finding holds, fails, or is inconclusive; a test that cannot fail is not counted.

A criterion is a difference with its interval (``clear.eval.two_level.Interval``): it ``holds`` when the
interval's lower bound is above 0, ``fails`` when its upper bound is below 0, and is ``inconclusive`` when
the interval covers 0. A criterion whose data cannot tell anything (every cell of both arms the same
value, e.g. SR 0 against SR 0: no interval can leave 0) is ``not informative`` and is reported, not
counted. A finding holds when every counted criterion holds, fails when any fails, and is inconclusive
otherwise (or when nothing could be counted). Inconclusive is a result, never read as a pass.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from clear.eval.two_level import Interval

HOLDS, FAILS, INCONCLUSIVE, NOT_INFORMATIVE = "holds", "fails", "inconclusive", "not informative"
VERDICTS = (HOLDS, FAILS, INCONCLUSIVE)


@dataclass(frozen=True)
class Criterion:
    """One tested difference of a finding."""

    name: str
    rule: str  # what it tests, in words ("CLEAR - IL DS on longest6 > 0")
    interval: Interval | None  # None: could not be computed (``reason`` says why)
    state: str  # HOLDS | FAILS | INCONCLUSIVE | NOT_INFORMATIVE
    reason: str = ""


def interval_state(low: float, high: float) -> str:
    """An interval's reading of its difference: above 0 holds, below 0 fails, covering 0 is inconclusive."""
    return HOLDS if low > 0 else FAILS if high < 0 else INCONCLUSIVE


def judge(name: str, rule: str, interval: Interval, *arrays: np.ndarray) -> Criterion:
    """The criterion's state from its interval; ``arrays``: the data it was computed from (a criterion whose
    arrays hold one value in every cell, the same in all, is not informative)."""
    if arrays and len({float(v) for a in arrays for v in np.ravel(a)}) == 1:
        value = float(np.ravel(arrays[0])[0])
        return Criterion(name, rule, interval, NOT_INFORMATIVE, f"every run scored {value:g} on every route")
    state = interval_state(interval.low, interval.high)
    shown = f"interval [{interval.low:.2f}, {interval.high:.2f}]"
    why = {HOLDS: "", FAILS: f"{shown} below 0", INCONCLUSIVE: f"{shown} covers 0"}[state]
    return Criterion(name, rule, interval, state, why)


def missing(name: str, rule: str, reason: str) -> Criterion:
    """A criterion that could not be computed (a suite not driven, a ladder point missing): inconclusive."""
    return Criterion(name, rule, None, INCONCLUSIVE, f"cannot be judged: {reason}")


def finding_verdict(criteria: Sequence[Criterion]) -> str:
    counted = [c.state for c in criteria if c.state != NOT_INFORMATIVE]
    if not counted:
        return INCONCLUSIVE
    if FAILS in counted:
        return FAILS
    return HOLDS if all(state == HOLDS for state in counted) else INCONCLUSIVE
