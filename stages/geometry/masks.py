"""Boolean masks compared pixel by pixel."""

from __future__ import annotations

import numpy as np


def mask_iou(a, b):
    """Intersection over union of two (H, W) bool masks: |a & b| / |a | b| (0 when both are empty)."""
    inter = np.count_nonzero(a & b)
    union = np.count_nonzero(a | b)
    return inter / union if union else 0.0
