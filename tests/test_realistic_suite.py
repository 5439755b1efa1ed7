"""The suites' accuracy row (stages/sim/realistic_suite.py): a result of several parts is judged as its union."""

import numpy as np
import pytest

from stages.geometry.solids import Union, SuperquadricSolid
from stages.sim.realistic_suite import accuracy_row


def _part(a, centre):
    return np.array([*a, 0.3, 0.3, 0.0, 0.0, 0.0, *centre], float)


# an L of two blocks: the truth, and the same two blocks as a reconstruction's parts
BAR = _part((0.06, 0.02, 0.02), (0.0, 0.0, 0.0))
POST = _part((0.02, 0.02, 0.05), (0.04, 0.0, 0.07))
TRUTH = Union([SuperquadricSolid(BAR), SuperquadricSolid(POST)])


def test_both_parts_count_not_the_largest_alone():
    whole = accuracy_row(np.stack([BAR, POST]), TRUTH, 400_000)
    largest = accuracy_row(BAR, TRUTH, 400_000)
    assert whole["iou"] == pytest.approx(1.0, abs=0.01)          # the union is the truth
    assert whole["volume_fraction"] == pytest.approx(1.0, abs=0.01)
    v_bar, v_post = (SuperquadricSolid(x).volume for x in (BAR, POST))
    assert largest["iou"] == pytest.approx(v_bar / (v_bar + v_post), abs=0.02)   # the bar alone: its share


def test_shape_iou_moves_the_union_onto_the_truth_by_its_centroid():
    moved = np.stack([BAR, POST])
    moved[:, 8:11] += (0.01, -0.005, 0.0)                         # the whole union 11 mm off
    row = accuracy_row(moved, TRUTH, 400_000)
    assert row["iou"] < 0.85                                      # off, so the plain IoU drops
    assert row["shape_iou"] == pytest.approx(1.0, abs=0.01)       # centred again, the shape is the truth's
    assert row["centre_error_relative"] == pytest.approx(np.hypot(0.01, 0.005) / 0.07, rel=0.1)


def test_one_part_given_either_way_is_the_same_row():
    x = _part((0.03, 0.02, 0.04), (0.1, 0.2, 0.05))
    truth = SuperquadricSolid(x + np.r_[np.zeros(8), 0.002, 0.0, 0.0])
    assert accuracy_row(x, truth, 200_000) == accuracy_row(x[None], truth, 200_000)
