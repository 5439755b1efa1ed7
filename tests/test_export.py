"""shapesil export: closed-form inertia, watertight meshes, URDF structure and inertia."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from scipy import integrate

from shapesil_cli.main import cli
from stages import export as ex
from stages.formats.fileformats import write_json
from stages.formats.superquadric_file import superquadric_document
from stages.geometry import superquadric as sq
from stages.geometry.poses import rot_x, rot_y, rot_z

SHAPES = [  # (a, e): box-like, cylinder-like, ellipsoid, mid-range, pinched, round-edged diamond
    ((1.0, 2.0, 3.0), (0.1, 0.1)),
    ((0.5, 0.5, 1.5), (0.1, 1.0)),
    ((1.0, 2.0, 3.0), (1.0, 1.0)),
    ((0.3, 0.2, 0.4), (0.5, 0.7)),
    ((1.0, 0.7, 0.5), (1.5, 0.3)),
    ((1.0, 1.0, 1.0), (2.0, 2.0)),
]


def numeric_second_moments(a, e):
    """int x^2, y^2, z^2 dV by adaptive quadrature over the exact region (first octant x 8)."""
    a1, a2, a3 = a
    e1, e2 = e

    def s(z):
        return max(0.0, 1.0 - (z / a3) ** (2 / e1)) ** (e1 / 2)

    def ymax(x, z):
        A = a1 * s(z)
        if A <= 0:
            return 0.0
        return a2 * s(z) * max(0.0, 1.0 - (x / A) ** (2 / e2)) ** (e2 / 2)

    def moment(fn):
        val, _ = integrate.dblquad(lambda x, z: fn(x, z) * ymax(x, z), 0, a3, 0, lambda z: a1 * s(z),
                                   epsabs=0, epsrel=1e-9)
        return 8 * val

    Mx = moment(lambda x, z: x * x)
    Mz = moment(lambda x, z: z * z)
    # int y^2 dV over the slice: y^3 / 3 instead of y
    My, _ = integrate.dblquad(lambda x, z: ymax(x, z) ** 3 / 3, 0, a3, 0, lambda z: a1 * s(z), epsabs=0, epsrel=1e-9)
    vol, _ = integrate.dblquad(lambda x, z: ymax(x, z), 0, a3, 0, lambda z: a1 * s(z), epsabs=0, epsrel=1e-9)
    return np.array([Mx, 8 * My, Mz]), 8 * vol


@pytest.mark.parametrize("a,e", SHAPES)
def test_second_moments_match_numerical_integration(a, e):
    numeric, vol = numeric_second_moments(a, e)
    assert vol == pytest.approx(sq.volume(*a, *e), rel=1e-6)  # the integrator integrates the right region
    np.testing.assert_allclose(ex.second_moments(a, e), numeric, rtol=1e-5)


def test_inertia_limits_sphere_box_cylinder():
    m = 3.0
    # sphere r = 2: 2/5 m r^2
    np.testing.assert_allclose(np.diag(ex.inertia_local((2, 2, 2), (1, 1), m)), [0.4 * m * 4] * 3, rtol=1e-12)
    # box (e -> 0) with half sizes 1, 2, 3: m (b^2 + c^2) / 3
    I = np.diag(ex.inertia_local((1, 2, 3), (1e-4, 1e-4), m))
    np.testing.assert_allclose(I, [m * (4 + 9) / 3, m * (1 + 9) / 3, m * (1 + 4) / 3], rtol=1e-3)
    # cylinder (e1 -> 0, e2 = 1), r = 1, half height 1.5: Izz = m r^2 / 2, Ixx = m (r^2 / 4 + h^2 / 3)
    I = np.diag(ex.inertia_local((1, 1, 1.5), (1e-4, 1.0), m))
    np.testing.assert_allclose(I, [m * (0.25 + 2.25 / 3), m * (0.25 + 2.25 / 3), m / 2], rtol=1e-3)


def test_inertia_world_matches_mesh_integration():
    x = np.array([0.3, 0.2, 0.4, 0.5, 0.7, 0.4, 1.1, -0.6, 1.0, -2.0, 0.5])
    mass = 2.5
    V, F = sq.mesh(x, resolution=256)
    mesh = trimesh.Trimesh(V, F, process=False)
    mesh.density = mass / mesh.volume
    assert np.linalg.norm(mesh.center_mass - x[8:11]) < 1e-9
    I_mesh = mesh.moment_inertia  # about the centre of mass, world axes
    I = ex.inertia_world(x, mass)
    assert np.abs(I - I_mesh).max() < 5e-3 * np.abs(I).max()
    assert abs(I[0, 1]) > 1e-3 * np.abs(I).max()  # rotated: off-diagonal terms are really tested


@pytest.mark.parametrize("a,e", SHAPES)
def test_default_mesh_is_watertight_and_within_one_percent(a, e):
    x = np.array([*a, *e, 0.3, 0.9, -0.4, 0.2, -0.1, 0.3])
    mesh = ex.superquadric_mesh(x)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.is_volume
    assert len(trimesh.graph.split(mesh)) == 1
    err = mesh.volume / sq.volume_of(x) - 1
    assert abs(err) < 0.01, err
    assert mesh.volume > 0  # outward faces


# --- files ----------------------------------------------------------------------------

X = np.array([0.05, 0.08, 0.12, 0.5, 0.7, 0.3, 0.9, -0.4, 0.2, -0.1, 0.3])


@pytest.fixture
def sq_json(tmp_path):
    p = tmp_path / "superquadric.json"
    write_json(p, superquadric_document(X, fit={"cost": 0.1}))
    return p


@pytest.mark.parametrize("ext", [".ply", ".stl", ".obj", ".glb"])
def test_cli_mesh_formats_round_trip(tmp_path, sq_json, ext):
    out = tmp_path / f"object{ext}"
    res = CliRunner().invoke(cli, ["export", str(sq_json), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == str(out)
    mesh = trimesh.load(str(out), force="mesh")
    mesh.merge_vertices()
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(sq.volume_of(X), rel=0.01)
    # world frame: the mesh sits at the centre and extends along the rotated axes
    np.testing.assert_allclose(mesh.center_mass, X[8:11], atol=1e-6)
    assert np.abs(sq.inside_outside(X, mesh.vertices) - 1).max() < 1e-4


def test_cli_object_frame_and_units(tmp_path, sq_json):
    out = tmp_path / "object.stl"
    res = CliRunner().invoke(cli, ["export", str(sq_json), "-o", str(out), "--frame", "object", "--units", "mm"])
    assert res.exit_code == 0, res.output
    m = trimesh.load(str(out), force="mesh")
    np.testing.assert_allclose(m.bounds, [[-50, -80, -120], [50, 80, 120]], atol=1e-3)


def parse_urdf(path):
    """Parse and structure-check a one-link URDF as a URDF loader would (urdfdom's rules)."""
    root = ET.parse(path).getroot()
    assert root.tag == "robot" and root.get("name")
    links = root.findall("link")
    assert len(links) == 1 and links[0].get("name")
    assert not root.findall("joint")
    link = links[0]
    inertial = link.find("inertial")
    origin = inertial.find("origin")
    xyz = np.array([float(v) for v in origin.get("xyz").split()])
    rpy = np.array([float(v) for v in origin.get("rpy").split()])
    assert xyz.shape == (3,) and rpy.shape == (3,)
    mass = float(inertial.find("mass").get("value"))
    assert mass > 0
    ie = inertial.find("inertia")
    keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    assert set(ie.attrib) == set(keys)
    v = {k: float(ie.get(k)) for k in keys}
    I = np.array([[v["ixx"], v["ixy"], v["ixz"]], [v["ixy"], v["iyy"], v["iyz"]], [v["ixz"], v["iyz"], v["izz"]]])
    w = np.linalg.eigvalsh(I)
    assert w.min() > 0  # positive definite
    assert w[0] + w[1] >= w[2] * (1 - 1e-9)  # the triangle inequality physics engines check
    meshes = []
    for tag in ("visual", "collision"):
        el = link.find(tag)
        o = el.find("origin")
        assert o.get("xyz").split() == ["0", "0", "0"] and o.get("rpy").split() == ["0", "0", "0"]
        meshes.append(el.find("geometry").find("mesh").get("filename"))
    assert meshes[0] == meshes[1]
    return {"xyz": xyz, "rpy": rpy, "mass": mass, "I": I, "mesh": path.parent / meshes[0]}


def urdf_rotation(rpy):
    r, p, y = rpy
    return rot_z(y) @ rot_y(p) @ rot_x(r)


def test_cli_urdf_inertia_matches_closed_form_and_mesh(tmp_path, sq_json):
    out = tmp_path / "thing.urdf"
    res = CliRunner().invoke(cli, ["export", str(sq_json), "-o", str(out), "--mass", "2.0"])
    assert res.exit_code == 0, res.output
    assert res.stdout.split() == [str(out), str(tmp_path / "thing_mesh.stl")]
    u = parse_urdf(out)
    assert u["mass"] == pytest.approx(2.0)
    np.testing.assert_allclose(u["xyz"], X[8:11], atol=1e-9)
    R = urdf_rotation(u["rpy"])
    np.testing.assert_allclose(R, sq.rotation(X), atol=1e-8)  # principal axes = superquadric axes
    I_link = R @ u["I"] @ R.T  # the tensor about the centre, in link (= world) axes
    np.testing.assert_allclose(I_link, ex.inertia_world(X, 2.0), rtol=1e-8, atol=1e-12)
    # the mesh the URDF names is watertight, in the link frame, and its own inertia agrees
    mesh = trimesh.load(str(u["mesh"]), force="mesh")
    mesh.merge_vertices()
    assert mesh.is_watertight
    mesh.density = 2.0 / mesh.volume
    np.testing.assert_allclose(mesh.center_mass, u["xyz"], atol=1e-6)
    assert np.abs(mesh.moment_inertia - I_link).max() < 0.02 * np.abs(I_link).max()


def test_cli_urdf_object_frame_density_and_millimetres(tmp_path):
    x = np.array([50.0, 80.0, 120.0, 0.5, 0.7, 0.3, 0.9, -0.4, 880.0, -924.0, 865.0])
    p = tmp_path / "mm.json"
    write_json(p, superquadric_document(x, units="mm"))
    out = tmp_path / "obj.urdf"
    res = CliRunner().invoke(cli, ["export", str(p), "-o", str(out), "--density", "500", "--frame", "object", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    u = parse_urdf(out)
    xm = ex.scaled_params(x, 1e-3)
    vol_m3 = sq.volume_of(xm)
    assert u["mass"] == pytest.approx(500 * vol_m3, rel=1e-9) == summary["mass"]
    np.testing.assert_allclose(u["xyz"], 0, atol=1e-12)
    np.testing.assert_allclose(u["rpy"], 0, atol=1e-12)
    np.testing.assert_allclose(np.diag(u["I"]), np.diag(ex.inertia_local(xm[:3], xm[3:5], u["mass"])), rtol=1e-8)
    mesh = trimesh.load(str(u["mesh"]), force="mesh")
    np.testing.assert_allclose(mesh.bounds, [[-0.05, -0.08, -0.12], [0.05, 0.08, 0.12]], atol=1e-6)
    np.testing.assert_allclose(summary["link_from_sq"], np.eye(4))


def test_cli_urdf_default_density_is_water(tmp_path, sq_json):
    out = tmp_path / "w.urdf"
    res = CliRunner().invoke(cli, ["export", str(sq_json), "-o", str(out), "-v"])
    assert res.exit_code == 0, res.output
    assert "density 1000" in res.stderr
    assert parse_urdf(out)["mass"] == pytest.approx(1000 * sq.volume_of(X), rel=1e-9)


@pytest.mark.parametrize("args,message", [
    (["-o", "{t}/x.xyz"], "unknown format '.xyz'"),
    (["-o", "{t}/x.stl", "--mass", "1"], "applies to .urdf output only"),
    (["-o", "{t}/x.urdf", "--mass", "1", "--density", "2"], "not both"),
    (["-o", "{t}/x.urdf", "--units", "mm"], "always in metres"),
    (["-o", "{t}/x.urdf", "--mass", "-1"], "--mass"),
    (["-o", "{t}/x.stl", "--resolution", "4"], "--resolution"),
])
def test_cli_bad_usage_exit_2(tmp_path, sq_json, args, message):
    res = CliRunner().invoke(cli, ["export", str(sq_json)] + [a.format(t=tmp_path) for a in args])
    assert res.exit_code == 2
    assert message in res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["superquadric.json"]


def test_cli_bad_input_exit_1_and_nothing_written(tmp_path, sq_json):
    runner = CliRunner()
    cases = []
    missing = tmp_path / "missing.json"
    cases.append((missing, "missing.json: no such file"))
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    cases.append((bad, "bad.json: malformed JSON"))
    wrong = tmp_path / "views.json"
    wrong.write_text(json.dumps({"format": "shapesil.views/1", "views": []}))
    cases.append((wrong, "is a 'views' file, expected 'superquadric'"))
    newer = tmp_path / "newer.json"
    newer.write_text(json.dumps({**json.loads(sq_json.read_text()), "format": "shapesil.superquadric/9"}))
    cases.append((newer, "newer than this shapesil reads"))
    furlong = tmp_path / "furlong.json"
    write_json(furlong, superquadric_document(X, units="furlong"))
    cases.append((furlong, "unknown length unit 'furlong'"))
    for src, message in cases:
        out = tmp_path / "out" / "obj.urdf"
        res = runner.invoke(cli, ["export", str(src), "-o", str(out)])
        assert res.exit_code == 1, (src, res.output)
        assert message in res.stderr and "Traceback" not in res.output
        assert len(res.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_cli_refuses_to_overwrite(tmp_path, sq_json):
    out = tmp_path / "obj.urdf"
    mesh_file = tmp_path / "obj_mesh.stl"
    mesh_file.write_text("keep me")
    runner = CliRunner()
    res = runner.invoke(cli, ["export", str(sq_json), "-o", str(out)])
    assert res.exit_code == 1
    assert "obj_mesh.stl: already exists and shapesil did not write it" in res.stderr
    assert mesh_file.read_text() == "keep me" and not out.exists()
    res = runner.invoke(cli, ["export", str(sq_json), "-o", str(out), "--overwrite"])  # not shapesil's: kept
    assert res.exit_code == 1 and "--overwrite replaces only files shapesil wrote" in res.stderr
    assert mesh_file.read_text() == "keep me" and not out.exists()
    mesh_file.unlink()
    assert runner.invoke(cli, ["export", str(sq_json), "-o", str(out)]).exit_code == 0
    res = runner.invoke(cli, ["export", str(sq_json), "-o", str(out)])
    assert res.exit_code == 1 and "obj.urdf: already exists (use --overwrite" in res.stderr
    res = runner.invoke(cli, ["export", str(sq_json), "-o", str(out), "--overwrite"])  # its own: replaced
    assert res.exit_code == 0, res.output
    assert trimesh.load(str(mesh_file), force="mesh").is_watertight


@pytest.mark.parametrize("ext", [".ply", ".stl", ".obj", ".glb"])
def test_every_mesh_says_shapesil_wrote_it_and_still_loads(tmp_path, sq_json, ext):
    from stages.formats.fileformats import written_kind

    out = tmp_path / f"m{ext}"
    assert CliRunner().invoke(cli, ["export", str(sq_json), "-o", str(out)]).exit_code == 0
    assert written_kind(out) == "mesh"
    assert trimesh.load(str(out), force="mesh").is_watertight
    res = CliRunner().invoke(cli, ["export", str(sq_json), "-o", str(out), "--overwrite"])
    assert res.exit_code == 0, res.output


def test_help_has_example():
    res = CliRunner().invoke(cli, ["export", "--help"])
    assert res.exit_code == 0 and "shapesil export out/superquadric.json -o object.urdf" in res.output


# --- several parts (issue 19) ----------------------------------------------------------------

def _two_boxes():
    """Two disjoint box-like parts, turned differently, of different sizes."""
    return np.stack([np.array([0.03, 0.02, 0.01, 0.1, 0.1, 0.3, 0.4, 0.5, 0.0, 0.0, 0.0]),
                     np.array([0.01, 0.015, 0.02, 0.1, 0.1, -0.7, 1.1, 0.2, 0.1, 0.02, -0.01])])


def _two_spheres(R=0.03, d=0.03):
    return np.stack([[R, R, R, 1.0, 1.0, 0, 0, 0, 0, 0, 0], [R, R, R, 1.0, 1.0, 0, 0, 0, d, 0, 0]]).astype(float)


def test_union_moments_of_disjoint_parts_follow_the_parallel_axis_theorem():
    X = _two_boxes()
    vol, c, I = ex.union_moments(X)
    V = np.array([sq.volume_of(x) for x in X])
    centre = (V[:, None] * X[:, 8:11]).sum(axis=0) / V.sum()
    expected = np.zeros((3, 3))
    for x, v in zip(X, V):
        R = sq.rotation(x)
        Mx, My, Mz = ex.second_moments(x[0:3], x[3:5])
        own = R @ np.diag([My + Mz, Mx + Mz, Mx + My]) @ R.T      # about its own centre, unit density
        dv = x[8:11] - centre
        expected += own + v * (dv @ dv * np.eye(3) - np.outer(dv, dv))   # Steiner
    assert vol == pytest.approx(V.sum(), rel=1e-12)
    np.testing.assert_allclose(c, centre, atol=1e-12)
    np.testing.assert_allclose(I, expected, rtol=1e-9, atol=1e-18)


def test_union_moments_of_overlapping_spheres_count_the_lens_once():
    R, d = 0.03, 0.03
    X = _two_spheres(R, d)
    vol, c, I = ex.union_moments(X)
    lens = np.pi * (4 * R + d) * (2 * R - d) ** 2 / 12
    assert vol == pytest.approx(2 * 4 / 3 * np.pi * R ** 3 - lens, rel=0.003)
    np.testing.assert_allclose(c, [d / 2, 0, 0], atol=2e-4)
    mesh = trimesh.boolean.union([trimesh.Trimesh(*sq.mesh(x, resolution=128)) for x in X], engine="manifold")
    mesh.density = 1.0                                   # an independent oracle: the mesh's own integrals
    assert np.abs(mesh.moment_inertia - I).max() < 0.02 * np.abs(I).max()


def _parts_json(tmp_path, X, units="m"):
    path = tmp_path / "superquadric.json"
    write_json(path, superquadric_document(X, units=units))
    return path


@pytest.mark.parametrize("ext", [".stl", ".obj", ".glb", ".ply"])
def test_cli_mesh_of_several_parts_is_one_watertight_union(tmp_path, ext):
    X = np.concatenate([_two_spheres(), _two_boxes() + np.array([0] * 8 + [0.0, 0.1, 0.0])])
    src = _parts_json(tmp_path, X)
    out = tmp_path / f"thing{ext}"
    res = CliRunner().invoke(cli, ["export", str(src), "-o", str(out), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["parts"] == 4
    mesh = trimesh.load(str(out), force="mesh")
    mesh.merge_vertices()
    assert mesh.is_watertight and mesh.body_count == 3   # the two spheres overlap: one body
    assert mesh.volume == pytest.approx(sq.union_volume(X), rel=0.01)


def test_cli_urdf_of_several_parts(tmp_path):
    X = _two_boxes()
    src = _parts_json(tmp_path, X)
    out = tmp_path / "thing.urdf"
    res = CliRunner().invoke(cli, ["export", str(src), "-o", str(out), "--mass", "0.5"])
    assert res.exit_code == 0, res.output
    parts = [tmp_path / "thing_part0.stl", tmp_path / "thing_part1.stl"]
    assert res.stdout.split() == [str(out), str(tmp_path / "thing_mesh.stl"), *map(str, parts)]
    root = ET.parse(out).getroot()
    (link,) = root.findall("link")
    visuals, collisions = link.findall("visual"), link.findall("collision")
    assert len(visuals) == 1 and len(collisions) == 2
    assert visuals[0].find("geometry/mesh").get("filename") == "thing_mesh.stl"
    assert [c.find("geometry/mesh").get("filename") for c in collisions] == ["thing_part0.stl", "thing_part1.stl"]
    for p, x in zip(parts, X):   # each collision mesh is its part, closed, where the part is
        m = trimesh.load(str(p), force="mesh")
        m.merge_vertices()
        assert m.is_watertight and m.volume == pytest.approx(sq.volume_of(x), rel=0.01)
        np.testing.assert_allclose(m.center_mass, x[8:11], atol=1e-5)
    inertial = link.find("inertial")
    xyz = np.array([float(v) for v in inertial.find("origin").get("xyz").split()])
    rpy = np.array([float(v) for v in inertial.find("origin").get("rpy").split()])
    ie = inertial.find("inertia")
    assert all(float(ie.get(k)) == 0 for k in ("ixy", "ixz", "iyz"))
    diag = np.array([float(ie.get(k)) for k in ("ixx", "iyy", "izz")])
    Rp = urdf_rotation(rpy)
    I_world = Rp @ np.diag(diag) @ Rp.T
    vol, c, I1 = ex.union_moments(X)
    np.testing.assert_allclose(xyz, c, atol=1e-9)
    np.testing.assert_allclose(I_world, I1 * 0.5 / vol, rtol=1e-6, atol=1e-14)
    union = trimesh.load(str(tmp_path / "thing_mesh.stl"), force="mesh")
    union.merge_vertices()
    assert union.is_watertight
    union.density = 0.5 / union.volume
    np.testing.assert_allclose(union.center_mass, xyz, atol=1e-5)
    assert np.abs(union.moment_inertia - I_world).max() < 0.02 * np.abs(I_world).max()


def test_cli_urdf_of_several_parts_in_the_largest_parts_frame(tmp_path):
    X = _two_boxes()
    src = _parts_json(tmp_path, X)
    out = tmp_path / "thing.urdf"
    res = CliRunner().invoke(cli, ["export", str(src), "-o", str(out), "--frame", "object", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["object_frame"].startswith("parts[0]")
    part0 = trimesh.load(str(tmp_path / "thing_part0.stl"), force="mesh")
    lo, hi = part0.bounds                                          # in its own frame: centred, axis-aligned
    np.testing.assert_allclose(hi, X[0, 0:3], rtol=1e-3)
    np.testing.assert_allclose(lo, -X[0, 0:3], rtol=1e-3)
