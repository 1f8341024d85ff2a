"""find_edge: the step-then-halve search shared by the intercept, the reach table and the last start."""
from __future__ import annotations

import pytest

from cell.kin.search import find_edge


@pytest.mark.parametrize("edge", [0.37, 1.0, 2.999, 3.0])
def test_finds_where_a_predicate_turns_false(edge):
    same, changed = find_edge(lambda t: t < edge, 0.0, 3.0, 0.25, 0.01)
    assert same < edge <= changed and changed - same <= 0.01


def test_finds_where_a_predicate_turns_true_and_counts_its_calls():
    calls = []

    def pred(t):
        calls.append(t)
        return t >= 1.6

    same, changed = find_edge(pred, 0.0, 10.0, 0.5, 0.05)
    assert not pred(same) and pred(changed) and changed - same <= 0.05
    assert len(calls) <= 1 + 4 + 4 + 2  # start, steps to 2.0, halvings, the two checks above


def test_none_when_every_step_agrees_and_the_last_step_is_t_max():
    seen = []
    assert find_edge(lambda t: seen.append(t) or True, 0.0, 3.0, 0.25, 0.05) is None
    assert seen[-1] == pytest.approx(3.0)
