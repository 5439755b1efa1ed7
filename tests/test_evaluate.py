"""shapesil evaluate: the rotation error modulo the truth's symmetries (a cylinder:
its axis; a sphere: none; a box: its 90-degree symmetries; a superquadric: its sign
flips, its z axis where a1 = a2), the truth in the fit's form, the truth carried
through segment, reconstruct and batch, and fitted boxes standing on the face they
lie on."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages import batch as bt
from stages import evaluate as ev
from stages.formats.fileformats import read_json
from stages.formats.viewset import read_views
from stages.geometry import superquadric as sq
from stages.geometry.poses import make_transform, rot_x, rot_z, zyz_to_matrix
from stages.geometry.solids import Box, Cylinder, Ellipsoid, SuperquadricSolid, Union
from stages.sim.simulate import orthogonal_views, scene_from_dict, simulate_capture


def signed_permutations():
    """The 48 signed permutation matrices, built independently of
    ``evaluate._signed_permutations``: the 24 rotations of the cube (scipy's
    octahedral group) and each of them mirrored through the origin."""
    from scipy.spatial.transform import Rotation

    turns = np.rint(Rotation.create_group("O").as_matrix())
    return [P for Q in turns for P in (Q, -Q)]


def labellings():
    """The 24 proper signed permutations: every way to name a frame's axes."""
    return [P for P in signed_permutations() if np.linalg.det(P) > 0]


def named(a, e, R, t, P):
    """The parameter vector of the solid (a, e, R, t) with its axes named by P:
    valid for every P when e1 = e2, else only for the P that keep z."""
    return sq.from_pose(np.abs(P).T @ np.asarray(a, float), e, R @ P, t)


def rot_axis(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = math.radians(deg)
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


R0 = zyz_to_matrix(0.3, 0.4, -0.2)
T0 = np.array([0.6, 0.1, 0.05])


# --- the rotation error, solid by solid --------------------------------------------------------

def test_cylinder_counts_only_its_axis():
    """A cylinder recovered with its axis 0.2 deg off and spun by any angle about it
    reads 0.2 deg (before: up to 42 deg, the spin counted)."""
    cyl = Cylinder(0.03, 0.1, make_transform(R0, T0))
    tilt = rot_axis(np.cross(R0[:, 2], [1.0, 0, 0]), 0.2)
    for spin in (0.0, 6.0, 33.0, 42.0, 90.0, 137.0):
        R = tilt @ R0 @ rot_z(math.radians(spin))
        x = sq.canonical(sq.from_pose([0.03, 0.03, 0.05], [0.014, 0.987], R, T0))
        p = ev.parameter_errors(x, cyl)
        assert p["rotation_error_deg"] == pytest.approx(0.2, abs=1e-6), spin
        assert "round" in p["rotation_symmetry"] and "z axis" in p["rotation_symmetry"]
        assert np.allclose(p["size_error"], 0, atol=1e-9)
    # a cylinder lying where it should stand is 90 deg off, whatever the spin
    x = sq.from_pose([0.03, 0.03, 0.05], [0.014, 0.987], R0 @ rot_x(math.pi / 2), T0)
    assert ev.parameter_errors(x, cyl)["rotation_error_deg"] == pytest.approx(90.0, abs=1e-6)


def test_sphere_has_no_rotation_error():
    ball = Ellipsoid([0.05, 0.05, 0.05], make_transform(R0, T0))
    for R in (np.eye(3), R0, rot_axis([1, 2, 3], 71.0)):
        p = ev.parameter_errors(sq.from_pose([0.05] * 3, [1.0, 1.0], R, T0), ball)
        assert p["rotation_error_deg"] is None and p["rotation_symmetry"].startswith("a sphere")


def test_ellipsoid_of_revolution_about_x():
    """Two equal radii across x: only the direction of x counts."""
    egg = Ellipsoid([0.08, 0.03, 0.03], make_transform(R0, T0))
    for spin in (0.0, 25.0, 70.0):
        R = rot_axis(R0[:, 1], 1.5) @ R0 @ rot_x(math.radians(spin))
        x = sq.canonical(sq.from_pose([0.08, 0.03, 0.03], [1.0, 1.0], R, T0))
        p = ev.parameter_errors(x, egg)
        assert p["rotation_error_deg"] == pytest.approx(1.5, abs=1e-6) and "x axis" in p["rotation_symmetry"]


def test_box_modulo_its_90_degree_symmetries():
    """A 50 x 80 x 30 mm box recovered 3 deg off reads 3 deg under every naming of
    its axes (sizes follow the naming); a quarter turn about its height is a
    symmetry of the axes (it reads 0 deg) but not of the sizes (they show it)."""
    a = np.array([0.025, 0.04, 0.015])
    box = Box(2 * a, make_transform(R0, T0))
    off = rot_axis([1, -2, 0.5], 3.0) @ R0
    for P in labellings():
        x = named(a, [0.03, 0.05], off, T0, P)
        p = ev.parameter_errors(x, box)
        assert p["rotation_error_deg"] == pytest.approx(3.0, abs=1e-6)
        assert np.allclose(p["size_error"], 0, atol=1e-12)
        assert p["rotation_symmetry"].startswith("axes alike")
    quarter = sq.from_pose(a, [0.03, 0.05], R0 @ rot_z(math.pi / 2), T0)  # sizes not swapped: another box
    p = ev.parameter_errors(quarter, box)
    assert p["rotation_error_deg"] == pytest.approx(0.0, abs=1e-6)
    assert np.allclose(np.abs(p["size_error"]), [0.015, 0.015, 0.0], atol=1e-12)


def test_general_superquadric_modulo_sign_flips_and_xy_naming():
    a, e = np.array([0.3, 0.2, 0.4]), np.array([0.5, 0.7])
    truth = SuperquadricSolid(sq.from_pose(a, e, R0, T0))
    keep_z = [P for P in labellings() if abs(P[2, 2]) == 1]
    assert len(keep_z) == 8
    for P in keep_z:  # every valid naming of the same solid: 0
        p = ev.parameter_errors(named(a, e, R0, T0, P), truth)
        assert p["rotation_error_deg"] == pytest.approx(0.0, abs=1e-5) and np.allclose(p["size_error"], 0, atol=1e-12)
        assert np.allclose(p["exponent_error"], 0, atol=1e-12)
    for axis, deg in (([0, 0, 1], 10.0), ([1, 0, 0], 4.0), ([1, 1, 1], 30.0)):  # real turns count, spin included
        R = R0 @ rot_axis(axis, deg)
        assert ev.parameter_errors(sq.from_pose(a, e, R, T0), truth)["rotation_error_deg"] == pytest.approx(deg, abs=1e-5)


def test_general_superquadric_with_a1_equal_a2_counts_its_z_axis_only():
    a, e = np.array([0.3, 0.3, 0.4]), np.array([0.5, 0.4])
    truth = SuperquadricSolid(sq.from_pose(a, e, R0, T0))
    R = rot_axis(R0[:, 0], 2.0) @ R0 @ rot_z(math.radians(20.0))
    p = ev.parameter_errors(sq.from_pose(a, e, R, T0), truth)
    assert p["rotation_error_deg"] == pytest.approx(2.0, abs=1e-6) and "z axis" in p["rotation_symmetry"]


def test_fit_with_alike_exponents_may_rename_z():
    """A fitted superquadric whose exponents are alike (the rule sq.canonical uses)
    may call any axis z: the renaming is followed, e1 and e2 swapping as canonical
    swaps them."""
    a, e = np.array([0.3, 0.2, 0.4]), np.array([0.5, 0.52])
    R = zyz_to_matrix(0.3, 1.4, -0.2)                   # its z 80 deg from vertical
    truth = SuperquadricSolid(sq.from_pose(a, e, R, T0))
    x = sq.canonical(sq.from_pose(a, e, R, T0))
    assert abs(sq.rotation(x)[:, 2] @ R[:, 2]) < 0.2    # canonical moved z
    p = ev.parameter_errors(x, truth)
    assert p["rotation_error_deg"] == pytest.approx(0.0, abs=1e-5)
    assert np.allclose(p["size_error"], 0, atol=1e-12)
    assert np.allclose(p["exponent_error"], 0, atol=1e-12)


@pytest.mark.parametrize("kind", ["box", "cylinder", "superquadric", "square", "ellipsoid", "sphere"])
def test_truth_in_the_fits_form_reads_equal_to_a_correct_fit(kind):
    """For a correct fit in any of its equal forms, the truth written in the fit's
    form equals the fit's canonical parameters (exponents aside: a box's are 0)."""
    rng = np.random.default_rng({"box": 1, "cylinder": 2, "superquadric": 3, "square": 4, "ellipsoid": 5, "sphere": 6}[kind])
    for _ in range(12):
        from stages.sim.scene_suite import random_rotation_deg

        R = zyz_to_matrix(*np.radians(random_rotation_deg(rng)))
        if rng.random() < 0.3:
            R = rot_z(rng.uniform(-3, 3))    # upright: theta 0, the snap
        a, e_true, e_fit = {
            "box": ([0.025, 0.04, 0.015], [0.0, 0.0], [0.02, 0.03]),
            "cylinder": ([0.03, 0.03, 0.05], [0.0, 1.0], [0.01, 1.0]),
            "superquadric": ([0.3, 0.2, 0.4], [0.5, 0.7], [0.5, 0.7]),
            "square": ([0.3, 0.3, 0.4], [0.5, 0.4], [0.5, 0.4]),
            "ellipsoid": ([0.3, 0.2, 0.4], [1.0, 1.0], [1.0, 1.0]),
            "sphere": ([0.2, 0.2, 0.2], [1.0, 1.0], [1.0, 1.0]),
        }[kind]
        eq = sq.from_pose(a, e_true, R, T0)
        x = sq.canonical(sq.from_pose(a, e_fit, R, T0))
        t = ev.truth_in_form_of(x, eq)
        assert np.allclose(t[[0, 1, 2, 8, 9, 10]], x[[0, 1, 2, 8, 9, 10]], atol=1e-9), (kind, t, x)
        d = (t[5:8] - x[5:8] + np.pi) % (2 * np.pi) - np.pi
        if kind in ("cylinder", "sphere", "square") or abs(x[6]) < 1e-9:
            # where ZYZ angles are not unique the frames must still agree (round axes: the axis)
            Rt, Rx = sq.rotation(t), sq.rotation(x)
            assert abs(Rt[:, 2] @ Rx[:, 2]) == pytest.approx(1.0, abs=1e-9)
        else:
            assert np.allclose(d, 0, atol=1e-7), (kind, t, x)
        if kind not in ("box", "cylinder"):
            assert np.allclose(t[3:5], x[3:5])


# --- end to end: realistic renders, automatic segmentation ---------------------------------------

def realistic_scene(obj, focus, seed, width=1280, height=960):
    """An object on a cluttered, unevenly lit table seen by three views from above
    (the sample's camera), as `simulate` renders it; no silhouettes kept."""
    return {"format": "shapesil.scene/1", "units": "m", "object": obj,
            "camera": {"width": width, "height": height,
                       "K": [[1150.0, 0.0, 641.3], [0.0, 1150.0, 478.9], [0.0, 0.0, 1.0]],
                       "dist": [-0.12, 0.05, 0.0004, -0.0003, 0.0]},
            "views": [{"name": f"view_{i:02d}", "azimuth_deg": az, "elevation_deg": 35.26, "distance": 0.35,
                       "focus": focus} for i, az in enumerate((15, 135, 255))],
            "render": {"style": "realistic", "seed": seed}}


def images_only(folder, scene):
    """Simulate ``scene`` into ``folder`` and drop the silhouettes (segmentation's job)."""
    simulate_capture(scene_from_dict(scene), folder)
    doc = json.loads((folder / "views.json").read_text())
    for v in doc["views"]:
        del v["silhouette"]
    (folder / "views.json").write_text(json.dumps(doc))
    shutil.rmtree(folder / "silhouettes")
    return folder / "views.json"


@pytest.fixture(scope="module")
def realistic(tmp_path_factory):
    """Images-only captures of a cylinder and of a 50 x 80 x 30 mm box lying flat
    and standing (seeds nobody tuned on), reconstructed by `shapesil reconstruct`
    (which segments them)."""
    root = tmp_path_factory.mktemp("realistic")
    c = [0.62, 0.08]
    scenes = {
        "cylinder": realistic_scene({"type": "cylinder", "radius": 0.03, "height": 0.1, "color": [40, 90, 200],
                                     "pose": {"position": c + [0.05], "euler_zyz_deg": [0, 0, 0]}}, c + [0.05], 21),
        "flat": realistic_scene({"type": "box", "size": [0.05, 0.08, 0.03], "color": [200, 30, 30],
                                 "pose": {"position": c + [0.015], "euler_zyz_deg": [25, 0, 0]}}, c + [0.015], 22),
        "upright": realistic_scene({"type": "box", "size": [0.05, 0.03, 0.08], "color": [200, 30, 30],
                                    "pose": {"position": c + [0.04], "euler_zyz_deg": [25, 0, 0]}}, c + [0.04], 23),
    }
    out = {}
    for name, scene in scenes.items():
        images_only(root / "caps" / name, scene)
        res = CliRunner().invoke(cli, ["reconstruct", str(root / "caps" / name), "-o", str(root / "out" / name), "-q"])
        assert res.exit_code == 0, res.output
        res = CliRunner().invoke(cli, ["evaluate", str(root / "out" / name / "superquadric.json")])  # the truth it carries
        assert res.exit_code == 0, res.output
        out[name] = (read_json(root / "out" / name / "superquadric.json", "superquadric"), json.loads(res.stdout))
    return root, out


@pytest.mark.slow
def test_realistic_cylinder_rotation_error_is_its_axis(realistic):
    doc, evaluation = realistic[1]["cylinder"]
    p = evaluation["parameters"]
    print("cylinder: rotation error %.3f deg, IoU %.4f" % (p["rotation_error_deg"], evaluation["iou"]))
    assert evaluation["iou"] > 0.98                       # measured 0.984
    # measured 0.000: the fit's axis is within the 0.5 deg that canonical reports as upright
    assert p["rotation_error_deg"] <= 0.5 and "z axis" in p["rotation_symmetry"]


@pytest.mark.slow
@pytest.mark.parametrize("pose, height_mm, across_mm", [("flat", 30, (80, 50)), ("upright", 80, (50, 30))])
def test_realistic_box_comes_back_standing_on_the_face_it_lies_on(realistic, pose, height_mm, across_mm):
    """The issue's 50 x 80 x 30 mm box: lying flat it came back on its side (a3 = 40 mm,
    theta = 90 deg). Now a3 is its height, theta 0, a1 and a2 its sides, and the
    truth column's sizes match."""
    doc, evaluation = realistic[1][pose]
    x = sq.params_to_vector(doc["parts"][0]["params"])
    p = evaluation["parameters"]
    print(pose, "a (mm):", np.round(1000 * x[0:3], 2), "e:", np.round(x[3:5], 4), "theta:", x[6],
          "rotation error %.3f deg" % p["rotation_error_deg"])
    assert x[6] == 0.0 and x[7] == 0.0
    assert 2000 * x[2] == pytest.approx(height_mm, abs=1.0)   # measured within 0.72 mm
    assert 2000 * x[0] == pytest.approx(across_mm[0], abs=1.0) and 2000 * x[1] == pytest.approx(across_mm[1], abs=1.0)
    t = p["truth_in_recovered_form"]
    assert 2000 * t["a3"] == pytest.approx(height_mm) and 2000 * t["a1"] == pytest.approx(across_mm[0])
    # measured 0.040 (flat) and 0.429 deg (upright): the refinement also corrects the cameras (issue 11), and
    # with the silhouettes of segment auto the upright box turns by their disagreement; the spin a wrong
    # canonical form gave was tens of degrees
    assert p["rotation_error_deg"] < (0.1 if pose == "flat" else 0.45)


# --- the truth carried through every stage -------------------------------------------------------

@pytest.fixture
def small_capture(tmp_path):
    """A quick simulated capture (320 x 240, silhouettes and images)."""
    scene = {"format": "shapesil.scene/1", "units": "m",
             "object": {"type": "box", "size": [0.5, 0.4, 0.7], "pose": {"euler_zyz_deg": [20, 30, 0]}},
             "camera": {"width": 320, "height": 240, "fov_deg": 50}, "views": orthogonal_views(2.5)}
    simulate_capture(scene_from_dict(scene), tmp_path / "cap")
    return tmp_path / "cap"


def test_truth_survives_segment_reconstruct_and_evaluate(small_capture, tmp_path):
    runner = CliRunner()
    cap = small_capture
    res = runner.invoke(cli, ["segment", str(cap), "-o", str(tmp_path / "seg"), "-q"])
    assert res.exit_code == 0, res.output
    seg = json.loads((tmp_path / "seg" / "views.json").read_text())
    assert seg["truth"] == "../cap/truth.json"                        # relative to the new file
    assert read_views(tmp_path / "seg").truth.resolve() == (cap / "truth.json").resolve()
    # a segmented copy segmented again still names the capture's truth
    res = runner.invoke(cli, ["segment", str(tmp_path / "seg"), "-o", str(tmp_path / "deeper" / "seg2"), "-q"])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "deeper" / "seg2" / "views.json").read_text())["truth"] == "../../cap/truth.json"
    res = runner.invoke(cli, ["reconstruct", str(tmp_path / "seg"), "-o", str(tmp_path / "out"), "-q"])
    assert res.exit_code == 0, res.output
    doc = read_json(tmp_path / "out" / "superquadric.json", "superquadric")
    assert doc["fit"]["truth"] == "../cap/truth.json" and doc["fit"]["views"] == "../seg/views.json"
    with_truth = runner.invoke(cli, ["evaluate", str(tmp_path / "out" / "superquadric.json"), "--truth", str(cap / "truth.json")])
    found = runner.invoke(cli, ["evaluate", str(tmp_path / "out" / "superquadric.json")])
    assert found.exit_code == 0, found.output
    a, b = json.loads(with_truth.stdout), json.loads(found.stdout)
    assert a["iou"] == b["iou"] > 0.95 and a["parameters"] == b["parameters"]
    # the whole tree moved elsewhere: the references are relative, so they still hold
    moved = tmp_path / "moved"
    moved.mkdir()
    for name in ("cap", "seg", "out"):
        shutil.copytree(tmp_path / name, moved / name)
    res = runner.invoke(cli, ["evaluate", str(moved / "out" / "superquadric.json")])
    assert res.exit_code == 0 and json.loads(res.stdout)["truth"] == str(moved / "out" / "../cap/truth.json")


def test_reconstruct_that_segments_names_the_truth_in_its_views(small_capture, tmp_path):
    doc = json.loads((small_capture / "views.json").read_text())
    for v in doc["views"]:
        del v["silhouette"]
    (small_capture / "views.json").write_text(json.dumps(doc))
    res = CliRunner().invoke(cli, ["reconstruct", str(small_capture), "-o", str(tmp_path / "out"), "-q"])
    assert res.exit_code == 0, res.output
    views = json.loads((tmp_path / "out" / "views.json").read_text())
    assert views["truth"] == "../cap/truth.json"
    assert read_json(tmp_path / "out" / "superquadric.json", "superquadric")["fit"]["truth"] == "../cap/truth.json"


def test_batch_finds_the_truth_a_segmented_copy_names(small_capture, tmp_path):
    """A batch over segmented copies only (no truth.json beside them): each row is
    evaluated against the truth its views name, and the summary's rotation error
    is evaluate's symmetry-aware one."""
    root = tmp_path / "root"
    res = CliRunner().invoke(cli, ["segment", str(small_capture), "-o", str(root / "seg"), "-q"])
    assert res.exit_code == 0, res.output
    assert not (root / "seg" / "truth.json").exists()
    res = CliRunner().invoke(cli, ["batch", str(root), "-o", str(tmp_path / "results"), "-q", "-j", "1"])
    assert res.exit_code == 0, res.output
    row = bt.read_summary(tmp_path / "results" / "summary.json")["datasets"][0]
    assert row["truth"] == "../cap/truth.json" and row["evaluation"]["iou"] > 0.95
    evaluation = read_json(tmp_path / "results" / "seg" / "evaluation.json", "evaluation")
    assert row["evaluation"]["rotation_error_deg"] == evaluation["parameters"]["rotation_error_deg"] < 1.0


@pytest.mark.slow
def test_batch_summary_rotation_error_of_a_cylinder(realistic, tmp_path):
    """The cylinder's row in a batch summary (and summary.csv) carries the axis-only
    rotation error (before: the spin about its axis, tens of degrees)."""
    root, _ = realistic
    res = CliRunner().invoke(cli, ["batch", str(root / "caps"), "-o", str(tmp_path / "results"), "-q", "-j", "1"])
    assert res.exit_code == 0, res.output
    rows = {r["name"]: r for r in bt.read_summary(tmp_path / "results" / "summary.json")["datasets"]}
    bars = {"cylinder": 0.05, "flat": 0.1, "upright": 0.45}  # measured 0.000, 0.040, 0.429 deg
    for name, bar in bars.items():
        assert rows[name]["evaluation"]["rotation_error_deg"] < bar, (name, rows[name]["evaluation"])
    csv_text = (tmp_path / "results" / "summary.csv").read_text().splitlines()
    col = csv_text[0].split(",").index("rotation_error_deg")
    for line in csv_text[1:]:
        assert float(line.split(",")[col]) < 0.45


def test_evaluate_without_a_truth_to_find(small_capture, tmp_path):
    (small_capture / "truth.json").unlink()
    res = CliRunner().invoke(cli, ["reconstruct", str(small_capture), "-o", str(tmp_path / "out"), "-q"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(cli, ["evaluate", str(tmp_path / "out" / "superquadric.json")])
    assert res.exit_code == 2 and "names no truth" in res.stderr and "--truth" in res.stderr
    assert "Traceback" not in res.output


def test_evaluate_a_truth_named_but_missing(small_capture, tmp_path):
    res = CliRunner().invoke(cli, ["reconstruct", str(small_capture), "-o", str(tmp_path / "out"), "-q"])
    assert res.exit_code == 0, res.output
    (small_capture / "truth.json").unlink()
    res = CliRunner().invoke(cli, ["evaluate", str(tmp_path / "out" / "superquadric.json")])
    assert res.exit_code == 1 and "truth.json" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert "Traceback" not in res.output


# --- the oracle of the renamings -----------------------------------------------------------------

def test_the_renamings_are_the_signed_permutations_built_another_way():
    """evaluate's 24 proper renamings (8 keeping z) are the rotations among the 48 signed
    permutations that scipy's cube group and the point reflection make."""
    def key(P):
        return tuple(np.rint(P).astype(int).ravel())

    every = signed_permutations()
    assert len({key(P) for P in every}) == 48
    assert all(sorted(np.abs(P).sum(axis=0)) == [1, 1, 1] and sorted(np.abs(P).sum(axis=1)) == [1, 1, 1] for P in every)
    proper = {key(P) for P in every if np.linalg.det(P) > 0}
    assert {key(P) for P in ev._signed_permutations(keep_z=False)} == proper and len(proper) == 24
    keep_z = {key(P) for P in every if np.linalg.det(P) > 0 and abs(P[2, 2]) == 1}
    assert {key(P) for P in ev._signed_permutations(keep_z=True)} == keep_z and len(keep_z) == 8


# --- the metric: grid_iou and the volume fraction against known values ---------------------------
# The recovered side is a superquadric; a box is its e1 = e2 -> 0 limit, and at e = 0.005 its volume is
# within 3e-5 of the box's, far below the tolerances here. Measured errors of grid_iou on these cases at
# 400 000 cells: under 4e-4 on the IoU, under 1e-3 on the volumes (one seeded point per cell).

CELLS = 400_000
SHARP = 0.005


def box_sq(a, R, t):
    return sq.from_pose(a, [SHARP, SHARP], R, t)


@pytest.mark.parametrize("d", [0.0, 0.01, 0.03, 0.06])
def test_iou_of_boxes_shifted_along_one_axis(d):
    """Two 80 x 50 x 30 mm boxes (turned by R0) shifted by d along their x axis: IoU = (2a - d) / (2a + d)."""
    a = np.array([0.04, 0.025, 0.015])
    truth = Box(2 * a, make_transform(R0, T0))
    iou, v_rec, v_true = ev.grid_iou(box_sq(a, R0, T0 + d * R0[:, 0]), truth, CELLS)
    assert iou == pytest.approx((2 * a[0] - d) / (2 * a[0] + d), abs=1.5e-3)
    assert v_rec == pytest.approx(np.prod(2 * a), rel=2e-3) and v_true == pytest.approx(np.prod(2 * a), rel=2e-3)


def test_iou_of_nested_boxes_is_the_volume_ratio():
    """A box inside another, off-centre: IoU = V_inner / V_outer, whichever side is the truth."""
    outer, inner = np.array([0.05, 0.04, 0.03]), np.array([0.03, 0.02, 0.01])
    off = R0 @ np.array([0.01, -0.015, 0.012])          # still inside: 0.03 + 0.01 <= 0.05, ...
    ratio = np.prod(inner) / np.prod(outer)
    iou, _, _ = ev.grid_iou(box_sq(inner, R0, T0 + off), Box(2 * outer, make_transform(R0, T0)), CELLS)
    assert iou == pytest.approx(ratio, abs=1.5e-3)
    iou, _, _ = ev.grid_iou(box_sq(outer, R0, T0), Box(2 * inner, make_transform(R0, T0 + off)), CELLS)
    assert iou == pytest.approx(ratio, abs=1.5e-3)


def test_iou_of_a_box_turned_45_degrees_about_its_square_axis():
    """A box with a square section turned 45 deg about that axis against itself: the section's
    intersection is a regular octagon, IoU = 1 / sqrt(2)."""
    a = np.array([0.03, 0.03, 0.05])
    truth = Box(2 * a, make_transform(R0, T0))
    iou, _, _ = ev.grid_iou(box_sq(a, R0 @ rot_z(math.pi / 4), T0), truth, CELLS)
    assert iou == pytest.approx(1 / math.sqrt(2), abs=1.5e-3)


@pytest.mark.parametrize("r, d", [(0.03, 0.0), (0.05, 0.0), (0.05, 0.02), (0.05, 0.07)])
def test_iou_and_volume_fraction_of_spheres(r, d):
    """A sphere of radius r against the truth's of radius R = 0.05, centres d apart: concentric,
    IoU = (r / R)^3; equal radii, the lens of the two, V = pi (4R + d)(2R - d)^2 / 12."""
    R = 0.05
    truth = Ellipsoid([R, R, R], make_transform(R0, T0), kind="sphere")
    x = sq.from_pose([r, r, r], [1.0, 1.0], np.eye(3), T0 + d * np.array([0.6, 0.0, 0.8]))
    if d == 0.0:
        expected = (min(r, R) / max(r, R)) ** 3
    else:
        lens = math.pi * (4 * R + d) * (2 * R - d) ** 2 / 12
        expected = lens / (2 * 4 / 3 * math.pi * R ** 3 - lens)
    iou, v_rec, v_true = ev.grid_iou(x, truth, CELLS)
    assert iou == pytest.approx(expected, abs=1.5e-3)
    assert v_rec == pytest.approx(4 / 3 * math.pi * r ** 3, rel=2e-3)
    assert v_true == pytest.approx(4 / 3 * math.pi * R ** 3, rel=2e-3)
    m = ev.evaluate_params(x, truth, CELLS)
    assert m["volume_fraction"] == pytest.approx((r / R) ** 3, rel=1e-9)  # analytic: no sampling in it
    assert m["centre_error"] == pytest.approx(d, abs=1e-12)


def test_volume_fraction_of_a_box_and_a_cylinder():
    """v_f = V_recovered / V_true with the textbook volumes: 8 a1 a2 a3 for a box (the e -> 0 limit),
    pi r^2 h for a cylinder (e1 -> 0, e2 = 1), 4/3 pi a1 a2 a3 for an ellipsoid."""
    a = np.array([0.04, 0.025, 0.015])
    box = Box(2 * a, make_transform(R0, T0))
    x = box_sq(1.1 * a, R0, T0)
    assert ev.evaluate_params(x, box, 100_000)["volume_fraction"] == pytest.approx(1.1 ** 3, rel=1e-4)
    cyl = Cylinder(0.03, 0.1, make_transform(R0, T0))
    x = sq.from_pose([0.03, 0.03, 0.05], [SHARP, 1.0], R0, T0)
    assert ev.evaluate_params(x, cyl, 100_000)["volume_fraction"] == pytest.approx(1.0, rel=1e-3)
    x = sq.from_pose([0.03, 0.03, 0.05], [1.0, 1.0], R0, T0)  # the ellipsoid inscribed in it
    assert ev.evaluate_params(x, cyl, 100_000)["volume_fraction"] == pytest.approx(2 / 3, rel=1e-9)


def test_iou_against_a_union_of_two_parts():
    """The truth a union of two overlapping boxes (a plus sign seen from above), the recovered
    superquadric one of them: IoU = V1 / (V1 + V2 - V_overlap); and the two parts apart: V1 / (V1 + V2)."""
    bar1, bar2 = np.array([0.06, 0.015, 0.02]), np.array([0.015, 0.045, 0.02])
    for gap, overlap in ((0.0, np.prod(2 * np.minimum(bar1, bar2))), (0.2, 0.0)):
        T2 = T0 + gap * R0[:, 0]
        truth = Union([Box(2 * bar1, make_transform(R0, T0)), Box(2 * bar2, make_transform(R0, T2))])
        v1, v2 = np.prod(2 * bar1), np.prod(2 * bar2)
        iou, _, v_true = ev.grid_iou(box_sq(bar1, R0, T0), truth, CELLS)
        assert iou == pytest.approx(v1 / (v1 + v2 - overlap), abs=1.5e-3), gap
        assert v_true == pytest.approx(v1 + v2 - overlap, rel=2e-3)


def independent_sq_inside(x, p):
    """The superquadric's inside test written from its definition (Barr; the thesis), not from
    ``superquadric``: world_from_sq = Rz(phi) Ry(theta) Rz(psi) (scipy's intrinsic "ZYZ")."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("ZYZ", x[5:8]).as_matrix()
    q = (np.asarray(p) - x[8:11]) @ R            # rows: R.T @ (p - t)
    a1, a2, a3, e1, e2 = x[:5]
    f = (np.abs(q[:, 0] / a1) ** (2 / e2) + np.abs(q[:, 1] / a2) ** (2 / e2)) ** (e2 / e1) + np.abs(q[:, 2] / a3) ** (2 / e1)
    return f <= 1.0


def test_grid_iou_agrees_with_an_independent_monte_carlo():
    """A general superquadric against a tilted cylinder it half covers: grid_iou's IoU and volumes
    within four standard errors of a plain Monte Carlo over a box that holds both, whose inside tests
    are written here from the definitions."""
    x = np.array([0.035, 0.022, 0.05, 0.6, 1.4, 0.4, 0.9, -0.3, 0.61, 0.11, 0.06])
    R_c = zyz_to_matrix(-0.5, 0.7, 0.2)
    cyl = Cylinder(0.028, 0.11, make_transform(R_c, T0))
    iou, v_rec, v_true = ev.grid_iou(x, cyl, CELLS)
    rng = np.random.default_rng(2026)
    lo, hi = T0 - 0.08, T0 + 0.08
    n = 2_000_000
    p = lo + rng.random((n, 3)) * (hi - lo)
    q = (p - T0) @ R_c
    in_cyl = (q[:, 0] ** 2 + q[:, 1] ** 2 <= 0.028 ** 2) & (np.abs(q[:, 2]) <= 0.055)
    in_sq = independent_sq_inside(x, p)
    assert not in_cyl[(np.abs(p - T0) > 0.079).any(axis=1)].any()    # the box holds both
    assert not in_sq[(np.abs(p - T0) > 0.079).any(axis=1)].any()
    n_union = np.count_nonzero(in_cyl | in_sq)
    mc = np.count_nonzero(in_cyl & in_sq) / n_union
    assert 0.2 < mc < 0.8                                             # a case that tests something
    se = math.sqrt(mc * (1 - mc) / n_union)
    assert abs(iou - mc) < 4 * se + 1e-3
    box_volume = float(np.prod(hi - lo))
    for v, inside in ((v_rec, in_sq), (v_true, in_cyl)):
        share = np.count_nonzero(inside) / n
        assert abs(v - share * box_volume) < 4 * box_volume * math.sqrt(share * (1 - share) / n) + 1e-3 * v
    assert v_true == pytest.approx(math.pi * 0.028 ** 2 * 0.11, rel=2e-3)
    assert v_rec == pytest.approx(sq.volume_of(x), rel=2e-3)


# --- several parts (issue 19) ----------------------------------------------------------------

def _sphere(r, centre):
    return np.array([r, r, r, 1.0, 1.0, 0, 0, 0, *centre])


def _two_part_truth(X):
    from stages.geometry.solids import Union

    return Union([SuperquadricSolid(x) for x in X])


def test_one_part_iou_draws_the_same_samples_as_a_stack_of_one():
    x = np.array([0.03, 0.02, 0.05, 0.4, 0.8, 0.3, 0.7, 0.2, 0.01, -0.02, 0.05])
    truth = Box([0.06, 0.05, 0.09], make_transform(zyz_to_matrix(0.3, 0.7, 0.2), [0.012, -0.02, 0.05]))
    assert ev.grid_iou(x, truth, 200_000) == ev.grid_iou(x[None], truth, 200_000)
    one = ev.evaluate_params(x, truth, 200_000)
    assert one["parts"] == one["truth_parts"] == 1 and "part_matches" not in one
    assert one["centre_recovered"] == x[8:11].tolist() and one["volume_recovered"] == sq.volume_of(x)
    assert one["parameters"]["rotation_error_deg"] is not None


def test_union_of_two_disjoint_parts_against_the_same_union():
    X = np.stack([_sphere(0.03, [0, 0, 0.03]),
                  np.array([0.02, 0.015, 0.01, 0.3, 0.6, 0.5, 0.2, 0.1, 0.09, 0.01, 0.02])])
    out = ev.evaluate_params(X, _two_part_truth(X), 500_000)
    vols = np.array([sq.volume_of(x) for x in X])          # disjoint: the union's volume is the sum
    centroid = (vols[:, None] * X[:, 8:11]).sum(axis=0) / vols.sum()   # each part's centroid is its centre
    assert out["parts"] == out["truth_parts"] == 2
    assert out["iou"] > 0.99
    assert out["volume_recovered"] == pytest.approx(vols.sum(), rel=0.01)
    assert out["volume_fraction"] == pytest.approx(1.0, abs=0.02)
    assert np.allclose(out["centre_recovered"], centroid, atol=5e-4)
    assert out["centre_error"] < 1e-3
    assert out["parameters"] is None and "n/a for several parts" in out["parameters_note"]
    pairs = sorted((m["part"], m["truth_part"]) for m in out["part_matches"])
    assert pairs == [(0, 0), (1, 1)]
    assert all(m["parameters"]["size_error_relative"] == pytest.approx([0, 0, 0], abs=1e-9)
               for m in out["part_matches"])


def test_union_of_two_overlapping_spheres_counts_the_lens_once():
    R, d = 0.03, 0.03
    X = np.stack([_sphere(R, [0, 0, 0]), _sphere(R, [d, 0, 0])])
    lens = math.pi * (4 * R + d) * (2 * R - d) ** 2 / 12       # the overlap of two equal spheres
    union = 2 * 4 / 3 * math.pi * R ** 3 - lens
    truth = _two_part_truth(X)
    out = ev.evaluate_params(X, truth, 500_000)
    assert out["volume_recovered"] == pytest.approx(union, rel=0.01)
    assert out["iou"] > 0.99
    assert np.allclose(out["centre_recovered"], [d / 2, 0, 0], atol=3e-4)
    # one sphere only against the union of both: IoU = V_sphere / V_union (a subset of the truth)
    one = ev.evaluate_params(X[0], truth, 500_000)
    assert one["iou"] == pytest.approx(4 / 3 * math.pi * R ** 3 / union, abs=0.01)
    assert one["parts"] == 1 and one["truth_parts"] == 2 and one["parameters"] is None
    assert len(one["part_matches"]) == 1 and one["part_matches"][0]["truth_part"] == 0


def test_evaluate_cli_on_a_multi_part_file_against_a_union_truth(tmp_path):
    from stages.formats.fileformats import write_json
    from stages.formats.superquadric_file import superquadric_document
    from stages.sim.simulate import truth_dict

    X = np.stack([_sphere(0.03, [0, 0, 0.03]), _sphere(0.02, [0.08, 0, 0.02])])
    write_json(tmp_path / "superquadric.json", superquadric_document(X, labels=["body", "knob"]))
    write_json(tmp_path / "truth.json", truth_dict(_two_part_truth(X), "m"))
    res = CliRunner().invoke(cli, ["evaluate", str(tmp_path / "superquadric.json"), "--truth",
                                   str(tmp_path / "truth.json"), "-o", str(tmp_path / "ev.json")])
    assert res.exit_code == 0, res.output
    doc = read_json(tmp_path / "ev.json", "evaluation")
    assert doc["parts"] == doc["truth_parts"] == 2 and doc["iou"] > 0.98
    assert "n/a for several parts" in res.stderr or "n/a for several parts" in doc["parameters_note"]
