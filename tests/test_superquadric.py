import json
import math

import numpy as np
import pytest
import trimesh

from stages.errors import ShapesilError
from stages.formats.superquadric_file import read_superquadric, superquadric_document
from stages.geometry import superquadric as sq

SHAPES = [(1.0, 1.0), (0.1, 0.1), (0.02, 0.02), (0.5, 0.7), (1.9, 1.5), (0.1, 1.0)]


def params(e, a=(1.0, 0.7, 0.4)):
    return np.array([*a, *e, 0.3, 0.5, 0.2, 1.0, 2.0, 3.0])


def test_volume_closed_form_known_cases():
    assert sq.volume(1, 1, 1, 1, 1) == pytest.approx(4 / 3 * math.pi, rel=1e-12)
    assert sq.volume(1, 2, 3, 1e-4, 1e-4) == pytest.approx(8 * 6, rel=1e-3)           # box limit
    assert sq.volume(1, 1, 1.5, 1e-4, 1.0) == pytest.approx(math.pi * 3, rel=1e-3)    # cylinder limit


@pytest.mark.parametrize("e", SHAPES)
def test_mesh_is_watertight_and_matches_the_closed_form_volume(e):
    x = params(e)
    V, F = sq.mesh(x, resolution=128)
    m = trimesh.Trimesh(V, F, process=False)
    assert m.is_watertight and m.is_winding_consistent
    assert m.volume == pytest.approx(sq.volume_of(x), rel=0.005)


@pytest.mark.parametrize("e", SHAPES)
def test_inside_outside_agrees_with_the_volume(e):
    x = params(e)
    rng = np.random.default_rng(3)
    P = rng.uniform(-1.1, 1.1, (400_000, 3)) @ sq.rotation(x).T + x[8:11]
    frac = sq.contains(x, P).mean()
    assert frac * 2.2 ** 3 == pytest.approx(sq.volume_of(x), rel=0.02)


@pytest.mark.parametrize("e", [(1.0, 1.0), (0.1, 0.1), (0.5, 0.7), (1.5, 0.3)])
def test_support_function_is_the_max_over_the_surface(e):
    x = params(e)
    V, _ = sq.mesh(None, x[0:3], x[3:5], resolution=256)
    rng = np.random.default_rng(0)
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    h = sq.support_local(n, x[0:3], x[3:5])
    brute = (n @ V.T).max(axis=1)
    assert np.all(h >= brute - 1e-9)  # the mesh is inscribed
    assert np.abs(h - brute).max() < 0.01


def test_tiny_exponents_do_not_overflow():
    x = params((0.02, 0.02))
    F = sq.inside_outside(x, [[10.0, 10.0, 10.0], [1.0, 2.0, 3.0]])
    assert np.all(np.isfinite(F) | (F == np.inf))
    assert sq.contains(x, x[8:11][None])[0]


def test_params_validation():
    with pytest.raises(ShapesilError, match="missing parameter 'e2'"):
        sq.params_to_vector({"a1": 1, "a2": 1, "a3": 1, "e1": 1})
    with pytest.raises(ShapesilError, match="must be positive"):
        sq.params_to_vector(dict(zip(sq.PARAM_NAMES, [1, 1, -1, 1, 1, 0, 0, 0, 0, 0, 0])))


def test_document_round_trip(tmp_path):
    from stages.formats.fileformats import write_json

    x = params((0.5, 0.7))
    write_json(tmp_path / "s.json", superquadric_document(x, "mm", fit={"cost": 1.0}))
    back, doc = read_superquadric(tmp_path / "s.json")
    assert np.allclose(back, x)
    assert doc["units"] == "mm"
    assert np.allclose(doc["parts"][0]["world_from_sq"], sq.world_from_sq(x))


def _reparameterise(x, rng):
    """The same solid with flipped/swapped axes and wrapped angles."""
    from stages.geometry.poses import rot_z

    R, a = sq.rotation(x), x[0:3].copy()
    F = np.diag(rng.choice([-1.0, 1.0], 3))
    if np.linalg.det(F) < 0:
        F[2, 2] = -F[2, 2]
    R = R @ F
    if rng.random() < 0.5:
        R = R[:, [1, 0, 2]]
        R[:, 2] = -R[:, 2]
        a = a[[1, 0, 2]]
    if abs(x[0] - x[1]) < 1e-12 and abs(x[4] - 1) < 1e-12:
        R = R @ rot_z(rng.uniform(-3, 3))  # round cross-section: any turn
    y = sq.from_pose(a, x[3:5], R, x[8:11])
    y[5] += 2 * np.pi * rng.integers(-1, 2)
    return y


@pytest.mark.parametrize("seed", range(6))
def test_canonical_form_is_unique_and_keeps_the_solid(seed):
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(20000, 3))
    for case in range(40):
        e = rng.uniform(0.1, 1.9, 2)
        a = rng.uniform(0.3, 1.0, 3)
        if case % 3 == 0:
            e[1] = e[0]          # all axes alike: z chosen by the rule
        if case % 4 == 0:
            a[1] = a[0]          # square cross-section
            if case % 8 == 0:
                e[1] = 1.0       # round cross-section
        x = np.array([*a, *e, *rng.uniform(-3, 3, 3), *rng.normal(size=3)])
        c = sq.canonical(x)
        differ = np.count_nonzero(sq.contains(x, P) != sq.contains(c, P))
        if e[0] != e[1] and sq.exponents_alike(*e):   # z re-chosen between exponents alike but unequal: reshaped a little
            assert differ <= 0.025 * np.count_nonzero(sq.contains(x, P)) + 2, (e, differ)
        else:
            assert differ <= 2
        assert np.allclose(sq.canonical(_reparameterise(x, rng)), c, atol=1e-7)
        assert c[0] >= c[1] and 0 <= c[6] <= np.pi / 2 and -np.pi <= c[5] <= np.pi and -np.pi <= c[7] <= np.pi


def test_canonical_upright_objects_report_heading_only():
    x = np.array([0.3, 0.2, 0.5, 0.1, 0.1, 0.0, 0.0, 0.0, 0, 0, 0])
    from stages.geometry.poses import rot_x, rot_z

    for tilt in (0.0, 1e-4, 0.003):
        R = rot_z(0.7) @ rot_x(tilt)
        c = sq.canonical(sq.from_pose(x[0:3], x[3:5], R, x[8:11]))
        assert c[6] == 0.0 and c[7] == 0.0 and c[5] == pytest.approx(0.7, abs=1e-3)


def _labellings():
    """The 24 proper signed permutation matrices: every way a fit may name a box's axes."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            P = np.zeros((3, 3))
            for col, (row, sgn) in enumerate(zip(perm, signs)):
                P[row, col] = sgn
            if np.linalg.det(P) > 0:
                out.append(P)
    return out


def _box_as_fitted(world_sizes_mm, heading_deg, P, e):
    """A box with full sizes ``world_sizes_mm`` along world x, y, z (turned about z by
    ``heading_deg``), its axes named as ``P`` says (own axis j is box axis P[:, j]),
    with exponents ``e``: one of the parameter vectors a fit may return for it."""
    from stages.geometry.poses import rot_z

    a_box = np.asarray(world_sizes_mm, float) / 2000.0
    R_box = rot_z(math.radians(heading_deg))
    return sq.from_pose(np.abs(P.T) @ a_box, e, R_box @ P, [0.62, 0.08, a_box[2]])


@pytest.mark.parametrize("e", [(0.033, 0.056), (0.0147, 0.0265), (0.039, 0.011), (0.01, 0.01)])
@pytest.mark.parametrize("world_sizes_mm", [(80, 50, 30), (50, 30, 80)], ids=["flat", "upright"])
def test_canonical_box_stands_on_the_face_it_lies_on(e, world_sizes_mm):
    """A 50 x 80 x 30 mm box lying flat (30 mm high) or standing (80 mm high), with
    the small unequal exponents fits give boxes, comes back upright (theta 0) with
    a3 its height, a1 its longer side, whichever of its axes the fit called z: one
    answer for all 24 labellings."""
    height = world_sizes_mm[2] / 2000.0
    across = sorted(world_sizes_mm[:2], reverse=True)
    first = None
    for P in _labellings():
        c = sq.canonical(_box_as_fitted(world_sizes_mm, 25.0, P, e))
        assert c[2] == pytest.approx(height), (P, c)
        assert c[6] == 0.0 and c[7] == 0.0
        assert c[0] == pytest.approx(across[0] / 2000.0) and c[1] == pytest.approx(across[1] / 2000.0)
        first = c if first is None else first
        assert np.allclose(c[[0, 1, 2, 5, 6, 7]], first[[0, 1, 2, 5, 6, 7]], atol=1e-9), (P, c, first)
    heading = math.radians(25.0 if world_sizes_mm[0] > world_sizes_mm[1] else 25.0 + 90.0)
    assert (first[5] - heading + math.pi / 2) % math.pi - math.pi / 2 == pytest.approx(0.0, abs=1e-9)


def test_exponents_alike_within_what_silhouettes_resolve():
    # fitted boxes (both exponents near the lower bound) are alike
    for e in ((0.033, 0.056), (0.0147, 0.0265), (0.039, 0.011), (0.0168, 0.044), (0.01, 0.045)):
        assert sq.exponents_alike(*e), e
    # shapes that differ visibly are not: a cylinder, a superquadric with e = (0.5, 0.7), a box against a rounded one
    for e in ((0.01, 1.0), (0.5, 0.7), (0.01, 0.07), (1.0, 1.1)):
        assert not sq.exponents_alike(*e), e
    assert sq.exponent_shape_difference(0.3, 0.3) == 0.0


def test_canonical_unlike_exponents_keep_their_z():
    """e = (0.5, 0.7) are not alike: z stays the axis e1 shapes, even lying flat."""
    P = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # its z along the 80 mm side, lying along world y
    c = sq.canonical(_box_as_fitted((50, 80, 30), 25.0, P, (0.5, 0.7)))
    assert c[2] == pytest.approx(0.04) and c[6] == pytest.approx(math.pi / 2)


def test_canonical_reshapes_alike_exponents_little():
    """When z is re-chosen between alike but unequal exponents the solid changes:
    its surface moves by at most 2.3% of the largest half-size along rays from the
    centre (the bound the docstring states, measured on other seeds)."""
    rng = np.random.default_rng(11)
    worst, n = 0.0, 0
    while n < 300:
        e1 = rng.uniform(0.01, 1.9)
        t = 2 ** (-e1 / 2) + rng.uniform(-sq.EXPONENT_SHAPE_TOL, sq.EXPONENT_SHAPE_TOL)
        e2 = -2 * math.log2(t)
        if not (0.005 < e2 < 1.95) or not sq.exponents_alike(e1, e2):
            continue
        n += 1
        a = rng.uniform(0.3, 1.0, 3)
        x = np.array([*a, e1, e2, *rng.uniform(-3, 3, 3), 0, 0, 0])
        V, _ = sq.mesh(sq.canonical(x), resolution=48)
        d = np.linalg.norm(V, axis=1)
        u = V / d[:, None]
        lo, hi = np.zeros(len(V)), np.full(len(V), 3.0)
        for _ in range(40):  # where each ray leaves the original solid
            mid = (lo + hi) / 2
            inside = sq.contains(x, u * mid[:, None])
            lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
        worst = max(worst, float(np.abs(lo - d).max() / a.max()))
    assert worst <= 0.023


def test_parts_round_trip_and_union_volume(tmp_path):
    """Version 2: a list of parts, each with its params, world_from_sq and volume; the
    top-level volume is the union's (disjoint parts add up, a part inside another adds nothing)."""
    from stages.formats.fileformats import write_json
    from stages.formats.superquadric_file import read_superquadric_parts

    a = np.array([0.05, 0.03, 0.02, 1, 1, 0.3, 0.2, 0.1, 0, 0, 0.0])
    far = a.copy(); far[8] = 1.0                         # disjoint
    inner = a.copy(); inner[0:3] *= 0.5                  # inside a
    write_json(tmp_path / "u.json", superquadric_document(np.stack([a, far, inner]), "m", labels=["body", "b", "c"]))
    X, doc = read_superquadric_parts(tmp_path / "u.json")
    assert X.shape == (3, 11) and np.allclose(X, [a, far, inner])
    assert doc["format"] == "shapesil.superquadric/2" and doc["parts"][0]["label"] == "body"
    assert [p["volume"] for p in doc["parts"]] == pytest.approx([sq.volume_of(a), sq.volume_of(far), sq.volume_of(inner)])
    assert doc["volume"] == pytest.approx(2 * sq.volume_of(a), rel=0.01)
    # two overlapping spheres of radius r at distance d: the lens formula
    r, d = 0.04, 0.05
    s1 = np.array([r, r, r, 1, 1, 0, 0, 0, 0, 0, 0.0]); s2 = s1.copy(); s2[8] = d
    lens = np.pi * (4 * r + d) * (2 * r - d) ** 2 / 12
    assert sq.union_volume(np.stack([s1, s2])) == pytest.approx(2 * sq.volume_of(s1) - lens, rel=0.01)
    with pytest.raises(ShapesilError, match="describes 3 superquadric parts"):
        read_superquadric(tmp_path / "u.json")


def test_version_1_files_still_read(tmp_path):
    """A shapesil.superquadric/1 file (one top-level params) migrates to a list of one part;
    its errors are told in its own layout."""
    from stages.formats.superquadric_file import read_superquadric_parts

    x = params((0.5, 0.7))
    v1 = {"format": "shapesil.superquadric/1", "units": "mm", "params": sq.vector_to_params(x),
          "world_from_sq": sq.world_from_sq(x).tolist(), "volume": sq.volume_of(x), "fit": {"cost": 2.0}}
    (tmp_path / "v1.json").write_text(json.dumps(v1))
    X, doc = read_superquadric_parts(tmp_path / "v1.json")
    assert np.allclose(X, [x]) and doc["format"] == "shapesil.superquadric/2" and doc["units"] == "mm"
    assert doc["parts"][0]["volume"] == pytest.approx(sq.volume_of(x)) and doc["fit"] == {"cost": 2.0}
    assert "params" not in doc
    one, _ = read_superquadric(tmp_path / "v1.json")
    assert np.allclose(one, x)
    (tmp_path / "bad.json").write_text(json.dumps({"format": "shapesil.superquadric/1", "params": {"a1": 1}}))
    with pytest.raises(ShapesilError, match=r"bad.json: invalid superquadric file at params: 'a2' is a required"):
        read_superquadric_parts(tmp_path / "bad.json")
