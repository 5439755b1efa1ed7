"""The rotation-vector helpers against an independent oracle (scipy's Rotation) and worked examples."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.geometry.rotations import matrix_from_axis_angle, matrix_from_rotvec, rotvec_from_matrix


def random_rotvecs(n, seed=0):
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axes * rng.uniform(0, math.pi, size=(n, 1))


def test_quarter_turn_about_z_maps_x_to_y():
    R = matrix_from_rotvec([0.0, 0.0, math.pi / 2])
    assert R @ [1.0, 0.0, 0.0] == pytest.approx([0.0, 1.0, 0.0], abs=1e-15)
    assert R @ [0.0, 1.0, 0.0] == pytest.approx([-1.0, 0.0, 0.0], abs=1e-15)
    assert rotvec_from_matrix(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])) == pytest.approx([0, 0, math.pi / 2],
                                                                                               abs=1e-15)


def test_matrices_agree_with_scipy_single_and_batched():
    W = random_rotvecs(200)
    want = Rotation.from_rotvec(W).as_matrix()
    assert np.abs(matrix_from_rotvec(W) - want).max() < 1e-14
    assert max(np.abs(matrix_from_rotvec(w) - m).max() for w, m in zip(W, want)) < 1e-14
    assert np.abs(matrix_from_axis_angle(W[0] * 7.0, np.linalg.norm(W[0])) - want[0]).max() < 1e-14


def test_vectors_agree_with_scipy_and_round_trip():
    W = random_rotvecs(200, seed=1)
    R = Rotation.from_rotvec(W).as_matrix()
    assert np.abs(rotvec_from_matrix(R) - W).max() < 1e-12
    assert np.abs(rotvec_from_matrix(R[5]) - W[5]).max() < 1e-12
    assert np.abs(matrix_from_rotvec(rotvec_from_matrix(R)) - R).max() < 1e-14


@pytest.mark.parametrize("size", [0.0, 1e-300, 1e-20, 1e-12, 1e-9, 3e-8])
def test_tiny_angles_give_no_nan(size):
    w = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]) * size
    want = Rotation.from_rotvec(w).as_matrix()
    for R in (matrix_from_rotvec(w), matrix_from_rotvec(w[None])[0]):
        assert np.all(np.isfinite(R)) and np.abs(R - want).max() < 1e-16 + 1e-15 * size
    back = rotvec_from_matrix(Rotation.from_rotvec(w).as_matrix())
    assert np.all(np.isfinite(back)) and np.abs(back - w).max() <= 1e-15
    assert np.all(rotvec_from_matrix(np.eye(3)) == 0)


def test_half_turn():
    for axis in ([1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 2.0, -2.0]):
        w = np.asarray(axis) / np.linalg.norm(axis) * math.pi
        R = matrix_from_rotvec(w)
        assert np.abs(R - Rotation.from_rotvec(w).as_matrix()).max() < 1e-14
        assert R @ w == pytest.approx(w, abs=1e-14)                 # the axis stays
        back = rotvec_from_matrix(R)
        assert np.linalg.norm(back) == pytest.approx(math.pi, abs=1e-12)
        # at pi, w and -w are the same rotation
        assert min(np.abs(back - w).max(), np.abs(back + w).max()) < 1e-12
        assert np.abs(matrix_from_rotvec(back) - R).max() < 1e-14
    # just short of a half turn the sign is determined
    w = np.array([0.0, 0.6, 0.8]) * (math.pi - 1e-6)
    assert np.abs(rotvec_from_matrix(matrix_from_rotvec(w)) - w).max() < 1e-9
