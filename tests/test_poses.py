import math

import numpy as np
import pytest

from stages.errors import ShapesilError
from stages.geometry.poses import (
    apply,
    check_rigid,
    e6pos_to_matrix,
    format_e6pos,
    invert,
    look_at,
    make_transform,
    matrix_to_abc,
    matrix_to_e6pos,
    matrix_to_zyz,
    orbit_pose,
    parse_e6pos,
    zyz_to_matrix,
)


@pytest.mark.parametrize("theta", [0.0, math.pi, 0.4, 2.8, 1e-12])
def test_zyz_round_trip_including_singularities(theta):
    rng = np.random.default_rng(1)
    for _ in range(50):
        phi, psi = rng.uniform(-math.pi, math.pi, 2)
        R = zyz_to_matrix(phi, theta, psi)
        back = matrix_to_zyz(R)
        assert np.allclose(zyz_to_matrix(*back), R, atol=1e-9)
        assert 0.0 <= back[1] <= math.pi


def test_zyz_convention_is_rz_ry_rz():
    R = zyz_to_matrix(0.3, 0.0, 0.0)
    assert np.allclose(R @ [1, 0, 0], [math.cos(0.3), math.sin(0.3), 0])
    R = zyz_to_matrix(0.0, math.pi / 2, 0.0)
    assert np.allclose(R @ [0, 0, 1], [1, 0, 0])  # Ry(90 deg) takes z to x


def test_look_at_is_an_opencv_camera():
    T = look_at([2.0, 0.0, 1.0], [0.0, 0.0, 1.0])
    z, y = T[:3, 2], T[:3, 1]
    assert np.allclose(z, [-1, 0, 0])          # optical axis towards the target
    assert np.allclose(y, [0, 0, -1])          # image down is world down
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    p_cam = apply(invert(T), [[0.0, 0.0, 1.0]])[0]
    assert np.allclose(p_cam, [0, 0, 2])       # the target is straight ahead


def test_orbit_pose_looks_at_focus_from_elevation():
    T = orbit_pose(90, 30, 2.0, [1, 2, 3])
    eye = T[:3, 3]
    assert np.allclose(eye, [1, 2 + 2 * math.cos(math.radians(30)), 3 + 2 * math.sin(math.radians(30))])
    assert np.allclose(apply(invert(T), [[1, 2, 3]])[0], [0, 0, 2])


def test_e6pos_parsing_is_robust():
    f = parse_e6pos("{E6POS: X 284.99, Y -694.39, Z 41.25, A 131.43, B -0.02, C 179.99, S 6, T 27, E1 0.0, E2 1.5E-3}")
    assert f["X"] == 284.99 and f["C"] == 179.99 and f["S"] == 6 and f["E2"] == 0.0015
    f = parse_e6pos("X 1,Y 2,Z 3,A 4,B 5,C 6")
    assert [f[k] for k in "XYZABC"] == [1, 2, 3, 4, 5, 6]
    f = parse_e6pos("{e6pos: x 1.123456789, y -2, z +3.5, a 0, b 0, c 0}")
    assert f["X"] == 1.123456789 and f["Z"] == 3.5
    with pytest.raises(ShapesilError, match="missing field"):
        parse_e6pos("{E6POS: X 1, Y 2, Z 3, A 4, B 5}")


def test_e6pos_matrix_round_trip_uses_kuka_abc():
    T = e6pos_to_matrix({"X": 100.0, "Y": -50.0, "Z": 300.0, "A": 90.0, "B": 0.0, "C": 0.0}, 0.001)
    assert np.allclose(T[:3, 3], [0.1, -0.05, 0.3])
    assert np.allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0])  # A rotates about z
    rng = np.random.default_rng(0)
    for _ in range(100):
        abc = (rng.uniform(-179, 179), rng.uniform(-89, 89), rng.uniform(-179, 179))
        T = e6pos_to_matrix(dict(X=1.0, Y=2.0, Z=3.0, A=abc[0], B=abc[1], C=abc[2]))
        assert np.allclose(matrix_to_abc(T[:3, :3]), abc, atol=1e-9)
        back = parse_e6pos(format_e6pos(matrix_to_e6pos(T), digits=9))
        assert np.allclose(e6pos_to_matrix(back), T, atol=1e-8)
        assert all(type(v) is float for v in matrix_to_e6pos(T).values())  # Pyro's serpent rejects numpy scalars


def test_check_rigid_rejects_bad_matrices():
    good = np.eye(4)
    assert check_rigid(good, "pose") is not None
    with pytest.raises(ShapesilError, match="4x4"):
        check_rigid(np.eye(3), "pose")
    bad = np.eye(4)
    bad[0, 0] = 1.1
    with pytest.raises(ShapesilError, match="pose: rotation is not orthonormal"):
        check_rigid(bad, "pose")
    bad = np.eye(4)
    bad[1, 3] = np.nan
    with pytest.raises(ShapesilError, match="non-finite"):
        check_rigid(bad, "pose")
    bad = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ShapesilError, match="reflection"):
        check_rigid(bad, "pose")
    with pytest.raises(ShapesilError, match="not a 4x4 matrix of numbers"):
        check_rigid([["a"] * 4] * 4, "pose")


def test_e6pos_convention_against_scipy_and_worked_examples():
    """KUKA's A, B, C are intrinsic Z, Y', X'' turns in degrees (R = Rz(A) Ry(B) Rx(C)), checked
    against scipy's ``Rotation.from_euler("ZYX", [A, B, C], degrees=True)``, which shares no code
    with geometry.poses, and against matrices worked by hand. The robot client and the simulated
    controller both read and write poses through these two functions."""
    from scipy.spatial.transform import Rotation

    # worked by hand: C = 180 turns the flange's z to point down (the usual tool-down pose), y flips too
    T = e6pos_to_matrix({"X": 500.0, "Y": -200.0, "Z": 800.0, "A": 0.0, "B": 0.0, "C": 180.0}, 0.001)
    assert np.allclose(T, [[1, 0, 0, 0.5], [0, -1, 0, -0.2], [0, 0, -1, 0.8], [0, 0, 0, 1]], atol=1e-12)
    # A = 90 then C = 90: Rz(90) = [[0,-1,0],[1,0,0],[0,0,1]], Rx(90) = [[1,0,0],[0,0,-1],[0,1,0]],
    # product [[0,0,1],[1,0,0],[0,1,0]]: the flange's x along the base's y, y along z, z (the tool) along x
    T = e6pos_to_matrix({"X": 0.0, "Y": 0.0, "Z": 0.0, "A": 90.0, "B": 0.0, "C": 90.0})
    assert np.allclose(T[:3, :3], [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12)
    # B = 30 alone: Ry(30) = [[c, 0, s], [0, 1, 0], [-s, 0, c]], the tool tipped from z towards +x
    c, s = math.sqrt(3) / 2, 0.5
    T = e6pos_to_matrix({"X": 0.0, "Y": 0.0, "Z": 0.0, "A": 0.0, "B": 30.0, "C": 0.0})
    assert np.allclose(T[:3, :3], [[c, 0, s], [0, 1, 0], [-s, 0, c]], atol=1e-12)
    assert np.allclose(matrix_to_abc(T[:3, :3]), (0.0, 30.0, 0.0), atol=1e-12)
    # the documented pose of a KR 6 (tool pointing down, turned 131 deg about the base's z)
    f = parse_e6pos("{E6POS: X 284.99, Y -694.39, Z 41.25, A 131.43, B -0.02, C 179.99}")
    T = e6pos_to_matrix(f)
    assert np.allclose(T[:3, :3], Rotation.from_euler("ZYX", [131.43, -0.02, 179.99], degrees=True).as_matrix(), atol=1e-12)
    assert T[2, 2] == pytest.approx(-1.0, abs=1e-6)                       # the tool points down
    assert math.degrees(math.atan2(T[1, 0], T[0, 0])) == pytest.approx(131.43, abs=0.02)

    rng = np.random.default_rng(7)
    for _ in range(200):
        abc = [rng.uniform(-180, 180), rng.uniform(-89.9, 89.9), rng.uniform(-180, 180)]
        R = Rotation.from_euler("ZYX", abc, degrees=True).as_matrix()
        T = e6pos_to_matrix(dict(X=1.0, Y=2.0, Z=3.0, A=abc[0], B=abc[1], C=abc[2]))
        assert np.allclose(T[:3, :3], R, atol=1e-12)
        assert np.allclose(matrix_to_abc(R), Rotation.from_matrix(R).as_euler("ZYX", degrees=True), atol=1e-7)
        f = matrix_to_e6pos(make_transform(R, [0.1, 0.2, 0.3]), 0.001)
        assert np.allclose([f["X"], f["Y"], f["Z"]], [100.0, 200.0, 300.0])
