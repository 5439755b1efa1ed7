"""stages.geometry.masks: IoU against pixel counts of known rectangles."""

import numpy as np

from stages.geometry.masks import mask_iou


def _rect(shape, y0, y1, x0, x1):
    m = np.zeros(shape, bool)
    m[y0:y1, x0:x1] = True
    return m


def test_iou_of_overlapping_rectangles_is_their_counted_overlap():
    a = _rect((60, 80), 10, 30, 10, 50)   # 20 x 40 = 800 pixels
    b = _rect((60, 80), 20, 40, 30, 70)   # 20 x 40 = 800 pixels, overlap rows 20-30, columns 30-50: 200
    assert mask_iou(a, b) == 200 / (800 + 800 - 200)
    assert mask_iou(b, a) == mask_iou(a, b)


def test_iou_of_nested_identical_disjoint_and_empty_masks():
    outer, inner = _rect((50, 50), 0, 40, 0, 40), _rect((50, 50), 10, 20, 10, 30)
    assert mask_iou(outer, inner) == 200 / 1600
    assert mask_iou(outer, outer) == 1.0
    assert mask_iou(inner, _rect((50, 50), 30, 50, 40, 50)) == 0.0
    empty = np.zeros((50, 50), bool)
    assert mask_iou(empty, empty) == 0.0 and mask_iou(empty, inner) == 0.0
