"""Test helpers that measure drawn outlines against a silhouette (used by the report tests)."""

import cv2
import numpy as np


def boundary_field(sil):
    """|signed distance| (pixels) of every pixel centre to the silhouette's boundary."""
    s = sil.astype(np.uint8)
    d_out = cv2.distanceTransform(s, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_in = cv2.distanceTransform(1 - s, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(s > 0, d_out - 0.5, d_in - 0.5)


def sample(field, pts):
    """Bilinear samples of ``field`` at (N, 2) image points."""
    h, w = field.shape
    x0 = np.clip(np.floor(pts[:, 0]).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(pts[:, 1]).astype(int), 0, h - 2)
    fx, fy = pts[:, 0] - x0, pts[:, 1] - y0
    return (field[y0, x0] * (1 - fx) * (1 - fy) + field[y0, x0 + 1] * fx * (1 - fy)
            + field[y0 + 1, x0] * (1 - fx) * fy + field[y0 + 1, x0 + 1] * fx * fy)
