"""shapesil grasp: the geometry, the planner, the files, the command, the report drawing,
and the benchmark's figures on seeded grasp scenes nobody tuned on (judged on the true object)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages import grasp as G
from stages.errors import ShapesilError
from stages.formats.fileformats import read_json, write_json
from stages.formats.grasps_file import read_grasps, to_contact_graspnet, to_gpd
from stages.formats.gripper_file import PRESETS, preset, read_gripper
from stages.formats.superquadric_file import superquadric_document
from stages.geometry import superquadric as sq
from stages.geometry.plane import horizontal
from stages.geometry.poses import invert, make_transform, rot_x, rot_z
from stages.geometry.rotations import matrix_from_rotvec
from stages.geometry.solids import Box, Cylinder, Ellipsoid, Union
from stages.sim.grasp_judge import holding_grasp, judge, judge_record, true_object

PANDA = preset("panda")
TABLE = horizontal(0.0)
CONFIDENT = {"confidence": 1.0, "view_coverage": 1.0, "weakest_direction": [0.0, 0.0, 1.0]}


def box_x(size, heading=0.3, centre=(0.5, 0.0), e=0.02):
    """A box-like superquadric of full ``size`` resting on z = 0."""
    return np.array([size[0] / 2, size[1] / 2, size[2] / 2, e, e, heading, 0.0, 0.0, centre[0], centre[1],
                     size[2] / 2])


# --- superquadric geometry --------------------------------------------------------------------

@pytest.mark.parametrize("e", [(0.02, 0.02), (0.3, 0.8), (1.0, 1.0), (1.5, 0.4), (0.1, 1.0), (1.9, 1.9)])
def test_line_intersection_finds_the_surface_and_its_normals(e):
    rng = np.random.default_rng(1)
    a = np.array([0.03, 0.02, 0.05])
    p0 = rng.normal(size=(400, 3)) * 0.02
    d = rng.normal(size=(400, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hit, s_lo, s_hi, n_lo, n_hi = G.line_intersection(p0, d, a, e)
    # brute force: does the line pass inside?  sample it densely
    s = np.linspace(-0.2, 0.2, 8001)
    pts = p0[:, None, :] + s[None, :, None] * d[:, None, :]
    inside = sq.log_inside_outside(pts.reshape(-1, 3), a, np.asarray(e)).reshape(400, -1) <= 0
    brute = inside.any(axis=1)
    assert (hit == brute).mean() >= 0.995 and hit.sum() > 100   # only grazing lines may differ
    both = hit & brute
    for s_, n_ in ((s_lo, n_lo), (s_hi, n_hi)):
        q = p0 + s_[:, None] * d
        lf = sq.log_inside_outside(q[both], a, np.asarray(e))
        assert np.abs(lf).max() < 1e-6                             # on the surface
        # the normal is the gradient of F, by central differences
        h = 1e-7
        grad = np.stack([(sq.log_inside_outside(q[both] + h * np.eye(3)[i], a, np.asarray(e))
                          - sq.log_inside_outside(q[both] - h * np.eye(3)[i], a, np.asarray(e))) / (2 * h)
                         for i in range(3)], axis=1)
        grad /= np.linalg.norm(grad, axis=1, keepdims=True)
        good = np.all(np.abs(q[both]) > 1e-4, axis=1)              # away from the axis planes' kinks
        cos = np.einsum("ij,ij->i", grad[good], n_[both][good])
        assert np.percentile(cos, 5) > 0.999
    assert np.all(s_lo[both] <= s_hi[both])
    # the brute-force interval agrees
    first = s[np.argmax(inside[both], axis=1)]
    assert np.abs(first - s_lo[both]).max() < 1e-4


def test_support_is_the_largest_projection():
    rng = np.random.default_rng(2)
    a, e = np.array([0.03, 0.02, 0.05]), np.array([0.4, 1.2])
    grid, _, _ = sq.surface_grid(a, e, 200, 400)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    brute = (grid.reshape(-1, 3) @ n.T).max(axis=0)
    assert np.allclose(G.support(n, a, e), brute, rtol=2e-3)


def test_gripper_boxes_follow_the_frame_definition():
    o = 0.06
    fp, fm, palm = G.gripper_boxes(PANDA, o, back=0.05)
    # finger: |x| <= w/2, o/2 <= y <= o/2 + t, pad/2 - L <= z <= pad/2 (stretched 0.05 back)
    assert np.allclose(fp, [[-0.01, 0.03, 0.01 - 0.05 - 0.05], [0.01, 0.042, 0.01]])
    assert np.allclose(fm, [[-0.01, -0.042, -0.09], [0.01, -0.03, 0.01]])
    assert np.allclose(palm, [[-0.0325, -0.1025, -0.04 - 0.06 - 0.05], [0.0325, 0.1025, -0.04]])
    corners = G.gripper_corners(PANDA, np.array([o]), np.array([0.04]), 0.05)[0]
    assert np.isclose(corners[:, 2].max(), 0.01) and np.isclose(corners[:, 2].min(), -0.15)
    assert np.isclose(np.abs(corners[:, 1]).max(), 0.1025)


def test_the_boxes_at_many_openings_are_the_boxes_at_each():
    o = np.concatenate([np.random.default_rng(0).uniform(0.0, 0.08, 500), [0.0, 0.08]])
    for back in (0.0, 0.05):
        many = G.gripper_boxes_at(PANDA, o, back)
        assert many.tobytes() == np.stack([G.gripper_boxes(PANDA, v, back) for v in o]).tobytes()


def test_the_separating_axis_test_never_misses_a_collision():
    """Conservative: whenever a surface point lies in a box, the test says 'not clear'."""
    rng = np.random.default_rng(3)
    a, e = np.array([0.03, 0.02, 0.04]), np.array([0.5, 0.7])
    grid, _, _ = sq.surface_grid(a, e, 60, 120)
    surf = grid.reshape(-1, 3)
    boxes = G.gripper_boxes(PANDA, 0.05, 0.0)
    n_hits = 0
    for _ in range(300):
        R = matrix_from_rotvec(rng.normal(size=(1, 3)))[0]
        c = rng.normal(size=3) * 0.04
        q = surf @ R.T + c          # the superquadric in the gripper frame
        touched = any(np.all((q >= lo) & (q <= hi), axis=1).any() for lo, hi in boxes)
        clear = G.clear_of_boxes(boxes, c[None], R[None], a[None], e, 0.0)[0]
        n_hits += touched
        assert not (touched and clear)
    assert n_hits > 50


# --- planning -----------------------------------------------------------------------------------

def test_a_standing_box_is_taken_from_above_across_its_narrow_side():
    x = box_x((0.06, 0.04, 0.10))
    plan = G.plan_grasps(x, PANDA, TABLE, CONFIDENT)
    assert plan.grasps and plan.grasps[0]["quality"] >= 0.95
    assert "confident" in plan.message
    q = [g["quality"] for g in plan.grasps]
    assert q == sorted(q, reverse=True) and all(0 <= v <= 1 for v in q)
    best = plan.grasps[0]
    T = best["world_from_grasp"]
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[:, 0], np.cross(R[:, 1], R[:, 2]))
    assert best["kind"] == "top" and R[2, 2] < -0.99
    assert abs(best["width"] - 0.04) < 1e-6
    assert abs(abs(R[:, 1] @ sq.rotation(x)[:, 1]) - 1) < 1e-9      # closing across the 4 cm side
    c = best["contacts"]
    assert np.allclose((c[0] + c[1]) / 2, T[:3, 3])                 # the origin midway between the contacts
    assert np.allclose(np.abs(np.einsum("ij,j->i", best["normals"], R[:, 1])), 1.0, atol=1e-6)
    # the palm clears the box's top and the fingertips stay above the table
    assert T[2, 3] + (0.04) >= 0.10 + 0.005 - 1e-9
    assert T[2, 3] - 0.01 > 0.002
    assert np.allclose(best["pregrasp_world_from_grasp"][:3, 3], T[:3, 3] - 0.05 * R[:, 2])
    assert np.allclose(best["retreat"]["direction"], [0, 0, 1])
    # deterministic
    again = G.plan_grasps(x, PANDA, TABLE, CONFIDENT)
    assert [g["quality"] for g in again.grasps] == q
    assert np.allclose(again.grasps[0]["world_from_grasp"], T)


def test_no_part_of_the_gripper_goes_below_the_support_plane():
    for x in (box_x((0.05, 0.035, 0.03)), box_x((0.12, 0.05, 0.04), 1.1),
              np.array([0.02, 0.02, 0.06, 0.02, 1.0, 0.0, math.pi / 2, 0.2, 0.45, 0.1, 0.02])):
        plan = G.plan_grasps(x, PANDA, TABLE, CONFIDENT, G.GraspOptions(top=20))
        assert plan.grasps
        for g in plan.grasps:
            T = g["world_from_grasp"]
            for o, back in ((g["opening"], 0.05), (g["width"], 0.0)):
                corners = G.gripper_corners(PANDA, np.array([o]), np.array([g["width"]]), back)[0]
                assert (corners @ T[:3, :3].T + T[:3, 3])[:, 2].min() >= 0.002 - 1e-9


def test_an_object_too_wide_gets_no_grasp_and_says_why():
    plan = G.plan_grasps(box_x((0.12, 0.10, 0.11)), PANDA, TABLE, CONFIDENT)
    assert plan.grasps == [] and "too wide" in plan.message and "80 mm" in plan.message
    ball = np.array([0.05, 0.05, 0.05, 1.0, 1.0, 0, 0, 0, 0.5, 0, 0.05])
    plan = G.plan_grasps(ball, PANDA, TABLE, CONFIDENT)
    assert plan.grasps == [] and "too wide" in plan.message


def test_a_plate_flat_on_the_table_gets_no_grasp_but_could_be_taken_in_the_air():
    plate = box_x((0.14, 0.11, 0.008))
    plan = G.plan_grasps(plate, PANDA, TABLE, CONFIDENT)
    assert plan.grasps == [] and "too flat" in plan.message
    floating = G.plan_grasps(plate, PANDA, None, CONFIDENT)   # no table: across its thickness
    assert floating.grasps and floating.grasps[0]["width"] < 0.01 and floating.grasps[0]["quality"] >= 0.9


def test_a_model_nobody_trusts_gives_no_confident_grasp():
    x = box_x((0.06, 0.04, 0.10))
    plan = G.plan_grasps(x, PANDA, TABLE, {"confidence": 0.0})
    assert plan.grasps and max(g["quality"] for g in plan.grasps) < 0.5
    assert "no confident grasp" in plan.message
    trusted = G.plan_grasps(x, PANDA, TABLE, {"confidence": 1.0})
    assert trusted.grasps[0]["quality"] > 2 * plan.grasps[0]["quality"] - 0.02


def test_a_poorly_seen_direction_is_avoided_for_closing():
    """With two views the depth along the missing direction is uncertain: the planner closes across the other."""
    x = box_x((0.05, 0.05, 0.05), heading=0.0, e=0.05)   # a cube: both horizontal closings equal
    base = G.plan_grasps(x, PANDA, TABLE, CONFIDENT)
    weak = {"confidence": 1.0, "view_coverage": 0.0, "weakest_direction": [1.0, 0.0, 0.0]}
    plan = G.plan_grasps(x, PANDA, TABLE, weak, G.GraspOptions(samples=96))
    top_weak = [g for g in plan.grasps if g["kind"] == "top"][0]
    assert abs(top_weak["closing"][1]) > 0.99                # closes along y, not along the weak x
    assert any(abs(g["closing"][0]) > 0.99 for g in base.grasps if g["kind"] == "top")


def test_millimetres_give_the_same_grasps_scaled():
    x = box_x((0.06, 0.04, 0.10))
    xm = x.copy()
    xm[[0, 1, 2, 8, 9, 10]] *= 1000
    m = G.plan_grasps(x, PANDA, TABLE, CONFIDENT, units="m")
    mm = G.plan_grasps(xm, PANDA, np.array([0, 0, 1.0, 0]), CONFIDENT, units="mm")
    assert [g["quality"] for g in m.grasps] == [g["quality"] for g in mm.grasps]
    for a, b in zip(m.grasps, mm.grasps):
        assert np.allclose(a["world_from_grasp"][:3, 3] * 1000, b["world_from_grasp"][:3, 3], atol=1e-6)
        assert np.isclose(a["width"] * 1000, b["width"]) and np.isclose(a["opening"] * 1000, b["opening"])
    with pytest.raises(ShapesilError, match="units"):
        G.plan_grasps(x, PANDA, TABLE, CONFIDENT, units="furlong")


# --- the judge (test equipment): its own geometry on hand-made cases ----------------------------

def test_the_judge_on_hand_made_grasps():
    box = Box([0.06, 0.04, 0.10], make_transform(None, [0.5, 0.0, 0.05]))
    obj = true_object(box, TABLE)
    down = np.column_stack([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]) @ rot_x(math.pi)   # z down, y along world -y
    good = make_transform(down, [0.5, 0.0, 0.08])
    r = judge(obj, PANDA, good, 0.07, 0.05, [0, 0, 1], 0.1)
    assert r["ok"] and abs(r["width"] - 0.04) < 1e-9
    assert not judge(obj, PANDA, make_transform(down, [0.56, 0.0, 0.08]), 0.07, 0.05)["meets"]   # beside the box
    narrow = judge(obj, PANDA, good, 0.041, 0.05)
    assert not narrow["width_ok"]                                          # 0.5 mm of room is not 4 mm
    tilted = make_transform(down @ rot_x(math.radians(30)), [0.5, 0.0, 0.08])
    t = judge(obj, PANDA, tilted, 0.079, 0.05, mu=0.5)
    assert t["meets"] and not t["friction_ok"] and judge(obj, PANDA, tilted, 0.079, 0.05, mu=0.7)["friction_ok"]
    deep = make_transform(down, [0.5, 0.0, 0.03])                        # palm down into the box
    assert not judge(obj, PANDA, deep, 0.07, 0.05)["palm_clear"]
    across_wide = make_transform(down @ rot_z(math.pi / 2), [0.5, 0.0, 0.08])   # closing along the 6 cm side
    assert not judge(obj, PANDA, across_wide, 0.05, 0.05)["corridor_clear"]    # fingers land on the box
    low = make_transform(down, [0.5, 0.0, 0.011])
    small = Box([0.06, 0.04, 0.02], make_transform(None, [0.5, 0.0, 0.01]))
    r = judge(true_object(small, TABLE), PANDA, low, 0.07, 0.05)
    assert r["meets"] and not r["table_clear"]                             # fingertips at 1 mm


def test_the_judge_holds_one_leg_whose_closing_line_runs_on_through_another():
    # two 2 cm legs standing 5 cm apart centre to centre (a stool's): the fingers close on the first; the
    # line runs on through the second, beyond a finger, which is not between the pads (it was counted as the
    # far contact: 7 cm "wide", and grasps on a stool's legs failed)
    legs = Union([Box([0.02, 0.02, 0.10], make_transform(None, [0.5, y, 0.05])) for y in (0.0, 0.05)])
    obj = true_object(legs, TABLE)
    down = np.column_stack([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]) @ rot_x(math.pi)   # closing along world y
    one = judge(obj, PANDA, make_transform(down, [0.5, 0.0, 0.08]), 0.04, 0.05, [0, 0, 1], 0.1)
    assert one["ok"] and abs(one["width"] - 0.02) < 1e-9
    # opened across both legs, both are between the pads: 7 cm, which a 4 cm opening cannot take
    both = judge(obj, PANDA, make_transform(down, [0.5, 0.025, 0.08]), 0.08, 0.05, [0, 0, 1], 0.1)
    assert both["meets"] and abs(both["width"] - 0.07) < 1e-9
    assert not judge(obj, PANDA, make_transform(down, [0.5, 0.025, 0.08]), 0.02, 0.05)["meets"]   # in the gap
    # opened 7 cm on the first leg, a finger comes down on the second: its corridor is not clear
    onto = judge(obj, PANDA, make_transform(down, [0.5, 0.0, 0.08]), 0.07, 0.05, [0, 0, 1], 0.1)
    assert not onto["corridor_clear"] and not onto["ok"]


def test_the_judge_sees_a_finger_buried_in_a_solid():
    big = Cylinder(0.2, 0.2, make_transform(None, [0.5, 0.0, 0.1]))
    obj = true_object(big, None, spacing=0.004)
    T = make_transform(None, [0.5, 0.0, 0.1])
    r = judge(obj, PANDA, T, 0.05, 0.0)
    assert not r["corridor_clear"] and not r["palm_clear"]


def test_the_judge_finds_a_holding_grasp_where_one_exists_and_none_where_none_does():
    # the oracle of bench_parts' "holdable": a search by the judge alone, on the true mesh
    for solid, table in ((Ellipsoid([0.03, 0.03, 0.03], make_transform(None, [0.5, 0.0, 0.2])), None),
                         (Box([0.06, 0.04, 0.10], make_transform(None, [0.5, 0.0, 0.05])), TABLE),
                         (_hammer()[0], TABLE)):
        obj = true_object(solid, table)
        g = holding_grasp(obj, PANDA, np.random.default_rng(0))
        assert g is not None and judge_record(obj, PANDA, g)["ok"]
        assert g["opening"] <= PANDA.max_opening
    # 82 mm across every way (the panda opens 80 mm): nothing holds it, in the air or on the table
    for table in (None, TABLE):
        ball = Ellipsoid([0.041, 0.041, 0.041], make_transform(None, [0.5, 0.0, 0.041 if table is not None else 0.2]))
        assert holding_grasp(true_object(ball, table), PANDA, np.random.default_rng(0)) is None
    # a 2 cm slab flat on the table: narrow only across its thickness, where the fingers would meet the table
    slab = Box([0.12, 0.12, 0.02], make_transform(None, [0.5, 0.0, 0.01]))
    assert holding_grasp(true_object(slab, TABLE), PANDA, np.random.default_rng(0)) is None
    assert holding_grasp(true_object(slab, None), PANDA, np.random.default_rng(0)) is not None


# --- files -------------------------------------------------------------------------------------------

def test_gripper_presets_and_files_round_trip(tmp_path):
    for name in PRESETS:
        g = preset(name)
        path = tmp_path / f"{name}.json"
        write_json(path, g.to_dict())
        back = read_gripper(path)
        assert back == g and np.allclose(back.flange_from_grasp, g.flange_from_grasp)
    assert preset().max_opening == 0.08
    mm = dict(PANDA.to_dict(), units="mm", max_opening=80.0, finger_length=50.0, finger_width=20.0,
              finger_thickness=12.0, pad_length=20.0, palm=[65.0, 205.0, 60.0])
    mm.pop("flange_from_grasp")
    write_json(tmp_path / "mm.json", mm)
    g = read_gripper(tmp_path / "mm.json")
    assert np.isclose(g.max_opening, 0.08) and g.units == "m" and np.allclose(g.palm, PANDA.palm)


@pytest.mark.parametrize("change, message", [
    ({"finger_length": -0.05}, "finger_length"),
    ({"format": "shapesil.gripper/2"}, "newer"),
    ({"palm": [0.1, 0.2]}, "palm"),
    ({"min_opening": 0.09}, "min_opening"),
    ({"pad_length": 0.2}, "pad_length"),
])
def test_bad_gripper_files_are_refused_by_name(tmp_path, change, message):
    doc = dict(PANDA.to_dict(), **change)
    write_json(tmp_path / "g.json", doc)
    with pytest.raises(ShapesilError, match=message) as exc:
        read_gripper(tmp_path / "g.json")
    assert "g.json" in str(exc.value)


def _sq_file(tmp_path, x, units="m", quality=None, name="superquadric.json"):
    path = tmp_path / name
    write_json(path, superquadric_document(x, units, quality=quality or CONFIDENT))
    return path


def test_run_grasp_writes_a_valid_grasps_file(tmp_path):
    sq_path = _sq_file(tmp_path, box_x((0.06, 0.04, 0.10)))
    out = tmp_path / "grasps.json"
    doc = G.run_grasp(sq_path, out, G.GraspOptions(top=4), support_plane=TABLE)
    back = read_grasps(out)
    assert back["format"] == "shapesil.grasps/1" and len(back["grasps"]) == 4
    assert back["superquadric"]["file"] == "superquadric.json" and back["support_plane"] == [0, 0, 1, 0]
    assert back["gripper"]["name"] == "panda" and "probability" in back["quality_meaning"]
    g = back["grasps"][0]
    assert np.allclose(g["_T"], doc["grasps"][0]["world_from_grasp"])
    assert set(g) >= {"world_from_grasp", "width", "opening", "approach_distance", "retreat", "quality",
                      "contacts", "normals"}
    assert g["retreat"]["direction"] == [0, 0, 1] and g["approach_distance"] == 0.05


def test_the_support_plane_comes_from_the_views_when_not_given(tmp_path):
    x = box_x((0.14, 0.11, 0.008))
    doc = superquadric_document(x, "m", fit={"views": "views.json"}, quality=CONFIDENT)
    write_json(tmp_path / "superquadric.json", doc)
    write_json(tmp_path / "views.json", {"format": "shapesil.views/1", "views": [], "support_plane": [0, 0, 2.0, 0]})
    out = G.run_grasp(tmp_path / "superquadric.json", tmp_path / "g.json")
    assert out["grasps"] == [] and "too flat" in out["message"] and out["support_plane_source"]


def test_flange_targets_compose_with_the_tcp_and_the_base(tmp_path):
    sq_path = _sq_file(tmp_path, box_x((0.06, 0.04, 0.10)))
    world_from_base = make_transform(rot_z(0.4), [0.1, -0.2, 0.05])
    write_json(tmp_path / "handeye.json", {"format": "shapesil.handeye/1", "units": "m",
                                            "flange_from_camera": np.eye(4).tolist(),
                                            "world_from_base": world_from_base.tolist()})
    doc = G.run_grasp(sq_path, tmp_path / "g.json", G.GraspOptions(top=2), TABLE, tmp_path / "handeye.json",
                      "0,0,0.1034,-45,0,0")
    tcp = G.parse_tcp("0,0,0.1034,-45,0,0")
    assert np.allclose(tcp, PANDA.flange_from_grasp)
    for g in doc["grasps"]:
        F = np.asarray(g["flange"]["base_from_flange"])
        assert np.allclose(world_from_base @ F @ tcp, g["world_from_grasp"])
        P = np.asarray(g["flange"]["pregrasp_base_from_flange"])
        assert np.allclose(world_from_base @ P @ tcp, g["pregrasp_world_from_grasp"])
        up = np.asarray(g["flange"]["retreat_base_from_flange"])
        assert np.allclose((world_from_base @ up)[:3, 3] - (world_from_base @ F)[:3, 3], [0, 0, 0.1])


def test_moveit_export_is_yaml_a_moveit_user_can_load(tmp_path):
    import yaml  # dask (the test extra) depends on PyYAML

    sq_path = _sq_file(tmp_path, box_x((0.06, 0.04, 0.10)))
    doc = G.run_grasp(sq_path, tmp_path / "g.json", G.GraspOptions(top=3), TABLE, moveit=tmp_path / "m.yaml")
    m = yaml.safe_load((tmp_path / "m.yaml").read_text())
    assert len(m["grasps"]) == 3
    g0, d0 = m["grasps"][0], doc["grasps"][0]
    assert g0["grasp_quality"] == d0["quality"]
    p = g0["grasp_pose"]["pose"]
    qx, qy, qz, qw = (p["orientation"][k] for k in "xyzw")
    R = np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
                  [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
                  [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]])
    world_from_link8 = np.asarray(d0["world_from_grasp"]) @ invert(PANDA.flange_from_grasp)
    assert np.allclose(R, world_from_link8[:3, :3], atol=1e-9)
    assert np.allclose([p["position"][k] for k in "xyz"], world_from_link8[:3, 3])
    assert g0["pre_grasp_posture"]["joint_names"] == ["panda_finger_joint1", "panda_finger_joint2"]
    assert np.isclose(g0["pre_grasp_posture"]["points"][0]["positions"][0], d0["opening"] / 2)
    assert np.isclose(g0["pre_grasp_approach"]["desired_distance"], 0.05)
    v = g0["pre_grasp_approach"]["direction"]["vector"]
    assert np.allclose([v["x"], v["y"], v["z"]], d0["approach"])
    G.run_grasp(sq_path, tmp_path / "g2.json", G.GraspOptions(top=3), TABLE, moveit=tmp_path / "m.json")
    assert json.loads((tmp_path / "m.json").read_text()) == m


def test_the_gpd_and_contact_graspnet_conventions():
    T = make_transform(rot_z(0.3) @ rot_x(2.0), [0.5, 0.1, 0.2])
    gpd = to_gpd(T, PANDA)
    assert np.allclose(gpd["approach"], T[:3, 2]) and np.allclose(gpd["binormal"], T[:3, 1])
    assert np.allclose(np.cross(gpd["approach"], gpd["binormal"]), gpd["axis"])   # R = [approach binormal axis]
    assert np.allclose(gpd["position"], T[:3, 3] - 0.04 * T[:3, 2])               # the base of the fingers
    cgn = to_contact_graspnet(T)
    assert np.allclose(cgn[:3, 0], T[:3, 1]) and np.allclose(cgn[:3, 2], T[:3, 2])   # x baseline, z approach
    assert np.allclose(cgn[:3, 3] + 0.1034 * cgn[:3, 2], T[:3, 3])


# --- the command --------------------------------------------------------------------------------

def test_cli_grasp_writes_and_summarises(tmp_path):
    sq_path = _sq_file(tmp_path, box_x((0.06, 0.04, 0.10)))
    out = tmp_path / "grasps.json"
    r = CliRunner().invoke(cli, ["grasp", str(sq_path), "-o", str(out), "--support-plane", "0,0,1,0", "--top", "3"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert summary["grasps"] == 3 and summary["confident"] == 3 and summary["best_kind"] == "top"
    assert len(read_json(out, "grasps")["grasps"]) == 3
    r = CliRunner().invoke(cli, ["grasp", str(sq_path), "-o", str(out)])
    assert r.exit_code == 1 and "already exists" in r.output
    r = CliRunner().invoke(cli, ["grasp", str(sq_path), "-o", str(out), "--overwrite", "--gripper", "robotiq-2f85"])
    assert r.exit_code == 0 and read_json(out, "grasps")["gripper"]["name"] == "robotiq-2f85"


def test_cli_grasp_on_an_object_no_grasp_holds(tmp_path):
    sq_path = _sq_file(tmp_path, box_x((0.12, 0.10, 0.11)))
    r = CliRunner().invoke(cli, ["grasp", str(sq_path), "-o", str(tmp_path / "g.json"), "--support-plane", "0,0,1,0"])
    assert r.exit_code == 0
    assert json.loads(r.stdout)["grasps"] == 0 and "too wide" in r.stderr


@pytest.mark.parametrize("args, code, message", [
    (["--support-plane", "0,0,0,1"], 2, "normal"),
    (["--tcp", "1,2"], 2, "X,Y,Z"),
    (["--moveit-frame", "base"], 2, "--moveit"),
    (["--top", "0"], 2, "--top"),
    (["--gripper", "no-such-gripper.json"], 1, "no-such-gripper.json"),
])
def test_cli_grasp_bad_usage(tmp_path, args, code, message):
    sq_path = _sq_file(tmp_path, box_x((0.06, 0.04, 0.10)))
    r = CliRunner().invoke(cli, ["grasp", str(sq_path), "-o", str(tmp_path / "g.json")] + args)
    assert r.exit_code == code and message in r.output, r.output
    assert not (tmp_path / "g.json").exists()


def test_cli_grasp_missing_or_wrong_input(tmp_path):
    r = CliRunner().invoke(cli, ["grasp", str(tmp_path / "nope.json"), "-o", str(tmp_path / "g.json")])
    assert r.exit_code == 1 and "nope.json" in r.output and "no such file" in r.output
    write_json(tmp_path / "views.json", {"format": "shapesil.views/1", "views": []})
    r = CliRunner().invoke(cli, ["grasp", str(tmp_path / "views.json"), "-o", str(tmp_path / "g.json")])
    assert r.exit_code == 1 and "expected 'superquadric'" in r.output
    assert not (tmp_path / "g.json").exists()


def test_cli_grasp_config_round_trip(tmp_path):
    r = CliRunner().invoke(cli, ["grasp", "--print-config", "--top", "2", "--gripper", "robotiq-2f140"])
    assert r.exit_code == 0 and "[grasp]" in r.stdout and "top = 2" in r.stdout
    (tmp_path / "c.toml").write_text(r.stdout)
    sq_path = _sq_file(tmp_path, box_x((0.06, 0.04, 0.10)))
    r = CliRunner().invoke(cli, ["grasp", str(sq_path), "-o", str(tmp_path / "g.json"), "--config",
                                 str(tmp_path / "c.toml")])
    assert r.exit_code == 0, r.output
    doc = read_json(tmp_path / "g.json", "grasps")
    assert len(doc["grasps"]) == 2 and doc["gripper"]["name"] == "robotiq-2f140"


# --- report drawing --------------------------------------------------------------------------------

def test_report_draws_the_grasps_over_the_views_and_in_the_cloud_picture(tmp_path):
    import cv2

    from stages import grasp_drawing
    from stages.reconstruct import run_reconstruct
    from stages.report import run_report
    from stages.sim.simulate import run_simulate

    scene = {"format": "shapesil.scene/1", "units": "m",
             "object": {"type": "box", "size": [0.06, 0.04, 0.1], "pose": {"position": [0.5, 0, 0.05]},
                        "color": [200, 30, 30]},
             "camera": {"width": 640, "height": 480, "fov_deg": 50},
             "views": [{"azimuth_deg": a, "elevation_deg": 35.26, "distance": 0.4, "focus": [0.5, 0, 0.05]}
                       for a in (10, 130, 250)]}
    write_json(tmp_path / "scene.json", scene)
    run_simulate(tmp_path / "scene.json", tmp_path / "cap")
    run_reconstruct(tmp_path / "cap" / "views.json", tmp_path / "run")
    plain = run_report(tmp_path / "run", tmp_path / "plain")
    G.run_grasp(tmp_path / "run" / "superquadric.json", tmp_path / "run" / "grasps.json", support_plane=TABLE)
    res = run_report(tmp_path / "run", tmp_path / "rep")
    assert "Grasps" in (tmp_path / "rep" / "index.html").read_text()
    gold = np.array(grasp_drawing.COLORS_BGR[0])
    for name in ("views/view_00.png", "cloud.png"):
        before = cv2.imread(str(tmp_path / "plain" / name))
        after = cv2.imread(str(tmp_path / "rep" / name))
        assert after.shape == before.shape
        if name == "cloud.png":
            gold_rgb = np.array([int(grasp_drawing.COLORS_HEX[0][i:i + 2], 16) for i in (5, 3, 1)])
            assert (np.abs(after.astype(int) - gold_rgb).sum(axis=2) < 40).sum() > 50
        else:
            assert (np.abs(after.astype(int) - gold).sum(axis=2) < 40).sum() > 200
            assert (np.abs(before.astype(int) - gold).sum(axis=2) < 40).sum() == 0
    assert not plain["notes"] or all("grasps" not in n for n in plain["notes"])
    (tmp_path / "run" / "grasps.json").write_text("{broken")
    res = run_report(tmp_path / "run", tmp_path / "rep2")
    assert any("grasps.json not drawn" in n for n in res["notes"])


# --- the benchmark's figures on seeds nobody tuned on ----------------------------------------------
#
# bench/bench_grasp.py measured, with segment auto's cross-view check and the table as the support
# plane: top-1, robust top-1 and precision@5 100 % in ideal conditions (seeds 0-2 and held-out 400-402),
# realistic 100 % / 100 % / 99.1-100 %, every confident top-1 grasp held, no confident grasp on an object
# none can hold (0/36). Seed 900 here (one scene per kind, 8 holdable and 3 not) measures 100 % in both
# conditions; the bars allow no top-1 failure and at most two of the forty top-5 grasps.

TEST_SEEDS = [900]      # never used by the bench or while tuning


@pytest.fixture(scope="module")
def judged_scenes():
    from stages.sim.grasp_scenes import HOLDABLE, reconstruct_scene, suite
    from stages.sim.grasp_scenes import TABLE as SCENE_TABLE

    rows = []
    for name, doc in suite(TEST_SEEDS, HOLDABLE + ("big-box", "plate", "flat-bar")):
        sc, recs = reconstruct_scene(doc, ("realistic", "ideal"))
        obj = true_object(sc.solid, SCENE_TABLE)
        for condition, rec in recs.items():
            plan = G.plan_grasps(rec.parts, PANDA, SCENE_TABLE, rec.quality, G.GraspOptions(top=5))
            rng = np.random.default_rng(7)
            judged = [judge_record(obj, PANDA, g, rng) for g in plan.grasps]
            rows.append({"name": name, "condition": condition, "holdable": doc["grasp_scene"]["holdable"],
                         "plan": plan, "judged": judged})
            print(f"\n[{condition}] {name}: confidence {rec.quality['confidence']:.2f}, {plan.message}; judged "
                  f"{[j['ok'] for j in judged]}, robust {[j['robust_passed'] for j in judged]}")
    return rows


def _figures(rows):
    hold = [r for r in rows if r["holdable"]]
    top1 = np.mean([bool(r["judged"]) and r["judged"][0]["ok"] for r in hold])
    robust = np.mean([bool(r["judged"]) and r["judged"][0]["robust"] for r in hold])
    precision = np.mean([j["ok"] for r in hold for j in r["judged"]])
    confident = [r for r in hold if r["plan"].grasps and r["plan"].grasps[0]["quality"] >= 0.5]
    print(f"\ntop-1 {top1:.3f}, robust top-1 {robust:.3f}, precision@5 {precision:.3f}, "
          f"confident on {len(confident)}/{len(hold)}")
    return hold, top1, robust, precision, confident


@pytest.mark.slow
def test_ideal_scenes_meet_the_grasp_bars(judged_scenes):
    hold, top1, robust, precision, confident = _figures([r for r in judged_scenes if r["condition"] == "ideal"])
    assert len(confident) == len(hold)
    assert top1 >= 0.95 and robust >= 0.95 and precision >= 0.95


@pytest.mark.slow
def test_realistic_scenes_meet_the_grasp_bars(judged_scenes):
    rows = [r for r in judged_scenes if r["condition"] == "realistic"]
    hold, top1, robust, precision, confident = _figures(rows)
    for r in rows:                      # never a confident grasp that fails
        for g, j in zip(r["plan"].grasps, r["judged"]):
            assert g["quality"] < 0.5 or j["ok"], (r["name"], g["rank"])
    assert all(r["judged"][0]["ok"] and r["judged"][0]["robust"] for r in confident)
    assert top1 >= 0.95 and robust >= 0.95 and precision >= 0.95


@pytest.mark.slow
def test_objects_no_grasp_can_hold_get_no_confident_grasp(judged_scenes):
    for r in judged_scenes:
        if not r["holdable"]:
            assert all(g["quality"] < 0.5 for g in r["plan"].grasps), (r["condition"], r["name"])
            assert not r["plan"].grasps or "no confident" in r["plan"].message


# --- several parts (issue 19) -----------------------------------------------------------------

def _mug(s=0.1, centre=(0.5, 0.0)):
    """A mug as stages/sim/realistic_suite.py makes it (a cylinder body, a box handle), standing on z = 0:
    the true union and its two parts as superquadrics."""
    from stages.formats.solid_file import solid_from_dict

    r, h = 0.3 * s, 0.8 * s
    c = np.array([centre[0], centre[1], h / 2])
    hc = c + [r + s * 0.12, 0, 0]
    truth = solid_from_dict({"type": "union", "parts": [
        {"type": "cylinder", "radius": r, "height": h, "pose": {"position": c.tolist()}},
        {"type": "box", "size": [s * 0.28, s * 0.08, h * 0.6], "pose": {"position": hc.tolist()}}]}, "mug")
    X = np.array([[r, r, h / 2, 0.05, 1.0, 0, 0, 0, *c],
                  [s * 0.14, s * 0.04, h * 0.3, 0.05, 0.05, 0, 0, 0, *hc]])
    return truth, X


def _hammer(centre=(0.5, 0.1)):
    """A hammer lying on z = 0: a handle of radius 12 mm, 240 mm along x, a box head across one end."""
    from stages.formats.solid_file import solid_from_dict

    c = np.array([centre[0], centre[1], 0.015])
    head = c + [0.105, 0, 0]
    truth = solid_from_dict({"type": "union", "parts": [
        {"type": "cylinder", "radius": 0.012, "height": 0.24, "pose": {"position": c.tolist(), "euler_zyz_deg": [0, 90, 0]}},
        {"type": "box", "size": [0.03, 0.10, 0.03], "pose": {"position": head.tolist()}}]}, "hammer")
    X = np.array([[0.012, 0.012, 0.12, 0.05, 1.0, 0, np.pi / 2, 0, *c],
                  [0.015, 0.05, 0.015, 0.05, 0.05, 0, 0, 0, *head]])
    return truth, X


def test_mug_grasps_clear_the_handle_and_hold_the_true_mug():
    truth, X = _mug()
    obj = true_object(truth, TABLE)
    plan = G.plan_grasps(X, PANDA, TABLE, CONFIDENT)
    assert len(plan.grasps) == 10 and plan.rejected[G.OTHER_PART] > 0
    assert {gr["part"] for gr in plan.grasps} <= {0, 1}
    for gr in plan.grasps:
        # no closing line through the handle into the body: the true union is held as planned
        assert judge_record(obj, PANDA, gr)["ok"], gr
        assert not G.blocked_by_part(X[1 - gr["part"]], gr["world_from_grasp"][None, :3, :3],
                                     gr["world_from_grasp"][None, :3, 3], np.array([gr["opening"]]), PANDA, 0.05)[0]
    # the body alone (the handle unknown) plans grasps closing along x, through the handle: the judge fails those
    body_only = G.plan_grasps(X[0], PANDA, TABLE, CONFIDENT)
    through = [gr for gr in body_only.grasps if abs(gr["closing"][0]) > 0.99]
    assert through and not any(judge_record(obj, PANDA, gr)["ok"] for gr in through)


def test_hammer_gets_grasps_on_its_handle():
    truth, X = _hammer()
    obj = true_object(truth, TABLE)
    plan = G.plan_grasps(X, PANDA, TABLE, CONFIDENT)
    handle = [gr for gr in plan.grasps if gr["part"] == 0]
    assert handle and handle[0]["quality"] > 0.7
    for gr in handle:
        assert abs(gr["closing"][0]) < 0.1                       # across the handle, not along it
        assert judge_record(obj, PANDA, gr)["ok"]


def test_a_small_hammer_lying_flat_is_held_low_and_said_to_be_risky(monkeypatch):
    """The suite's hammers lie 18-19 mm high (spent seed 770): a closing line a full margin above the pads' reach
    leaves no bite, and every depth was refused ("too flat"). The last variant keeps a fifth of the margin to the
    plane; the judge holds what it plans, and the quality says the table leaves little room."""
    from stages.formats.solid_file import solid_from_dict

    c = np.array([0.5, 0.1, 0.0093])
    head = c + [0.09, 0, 0]
    truth = solid_from_dict({"type": "union", "parts": [
        {"type": "cylinder", "radius": 0.0093, "height": 0.18,
         "pose": {"position": c.tolist(), "euler_zyz_deg": [0, 90, 0]}},
        {"type": "box", "size": [0.018, 0.065, 0.018], "pose": {"position": head.tolist()}}]}, "small hammer")
    X = np.array([[0.0093, 0.0093, 0.09, 0.05, 1.0, 0, np.pi / 2, 0, *c],
                  [0.009, 0.0325, 0.009, 0.05, 0.05, 0, 0, 0, *head]])
    obj = true_object(truth, TABLE)
    plan = G.plan_grasps(X, PANDA, TABLE, CONFIDENT)
    assert plan.grasps, plan.message
    assert all(judge_record(obj, PANDA, gr)["ok"] for gr in plan.grasps[:3])
    assert 0.1 < plan.grasps[0]["quality"] < 0.5     # 0.133 measured
    monkeypatch.setattr(G, "LOW_ROOM_DIVISOR", 1.0)   # without the last variant: nothing
    plan = G.plan_grasps(X, PANDA, TABLE, CONFIDENT)
    assert not plan.grasps and "too flat" in plan.message


@pytest.mark.parametrize("psi_deg", [0.0, 5.0, 11.25])
def test_a_round_bar_lying_on_the_table_is_closed_on_level_however_it_is_turned(monkeypatch, psi_deg):
    """A 24.6 mm bar (the suite's T handles' bars) lying on the table, turned about its own axis: on the 22.5 deg
    grid of closing directions alone the nearest could be 11 deg off level, the lower finger's outer edge 7 mm
    nearer the table, and at 11.25 deg no depth cleared it (at 5 deg the quality fell to 0.28)."""
    from stages.formats.solid_file import solid_from_dict

    r, c = 0.0123, [0.5, 0.0, 0.0123]
    truth = solid_from_dict({"type": "cylinder", "radius": r, "height": 0.127,
                             "pose": {"position": c, "euler_zyz_deg": [0, 90, 0]}}, "bar")
    x = np.array([r, r, 0.0635, 0.05, 1.0, 0, np.pi / 2, np.radians(psi_deg), *c])
    plan = G.plan_grasps(x, PANDA, TABLE, {"confidence": 0.9})
    best = plan.grasps[0]
    assert abs(best["closing"][2]) < 1e-9 and best["quality"] > 0.6             # 0.611 at every turn
    assert judge_record(true_object(truth, TABLE), PANDA, best)["ok"]
    if psi_deg == 11.25:
        monkeypatch.setattr(G, "_level_directions", lambda R_sq, plane, grid: np.zeros((0, 3)))
        assert not G.plan_grasps(x, PANDA, TABLE, {"confidence": 0.9}).grasps


# the multi-part suite's mugs (spent seeds) as the pipeline reconstructed them, with the confidence it gave:
# bodies 105-131 mm across (wider than the Panda opens), handles reaching 25-40 mm out of them
SUITE_MUGS = {
    (1560, 3, "air"): (0.57, [[0.06568, 0.06566, 0.09427, 0.17828, 1.00188, 0.07422, 0.83302, -0.30987, 0.59565,
                                -0.00043, 0.11483],
                               [0.06221, 0.03913, 0.00925, 0.52506, 0.06156, -1.99794, 1.0525, 2.42146, 0.63344,
                                -0.03893, 0.095]]),
    (1592, 5, "table"): (0.94, [[0.05297, 0.05287, 0.07063, 0.01, 1.00336, 1.72293, 1.57032, -0.03747, 0.6645,
                                 -0.08169, 0.05283],
                                [0.04291, 0.00399, 0.0132, 0.25682, 0.26926, 0.01166, 0.01275, -1.42855, 0.66414,
                                 -0.08025, 0.11249]]),
}


@pytest.mark.parametrize("seed, views, placement", list(SUITE_MUGS))
def test_a_wide_mug_is_held_by_its_handle_short_of_the_body(monkeypatch, seed, views, placement):
    """Every grasp through the handle's centre put a fingertip or a finger's edge into the body (1560 in the air,
    1592 on its side with its handle up): no grasp at all, where the judge holds the true mug by its handle.
    Pulled back and slid along the pads, the blocked grasps clear the body and hold."""
    from stages.sim.parts_suite import parts_scene
    from stages.sim.simulate import scene_from_dict

    doc = parts_scene(seed, None, views, placement)
    plane = None if doc.get("support_plane") is None else np.asarray(doc["support_plane"], float)
    obj = true_object(scene_from_dict(doc).solid, plane)
    conf, X = SUITE_MUGS[(seed, views, placement)]
    X = np.array(X)
    plan = G.plan_grasps(X, PANDA, plane, {"confidence": conf})
    assert len(plan.grasps) >= 8 and {gr["part"] for gr in plan.grasps} == {1}
    assert all(judge_record(obj, PANDA, gr)["ok"] for gr in plan.grasps)   # 10 and 10 measured, all held
    assert plan.grasps[0]["quality"] > 0.65                               # 0.681, 0.740 measured
    monkeypatch.setattr(G, "MOVE_BACK", ())
    monkeypatch.setattr(G, "MOVE_SIDE", ())
    assert not G.plan_grasps(X, PANDA, plane, {"confidence": conf}).grasps


def test_a_t_handle_lying_on_the_table_is_held_by_its_bar_beside_the_stem(monkeypatch):
    """The suite's T handle 1477 (spent; three views, as reconstructed, confidence 0.25): every grasp across the bar's
    centre closes into the stem, which meets the bar there; slid along the bar by one and a half finger widths
    (30 mm: the stem's 11 mm and the pad's 20 mm) it clears. Slides of up to three quarters of a finger width: nothing."""
    from stages.sim.parts_suite import parts_scene
    from stages.sim.simulate import scene_from_dict

    X = np.array([[0.01232, 0.01232, 0.06343, 0.01, 0.99387, 2.81526, 1.57063, -1.06071, 0.58106, -0.11767, 0.01232],
                  [0.00559, 0.00559, 0.03113, 0.02873, 0.96058, -1.89788, 1.57034, 1.93507, 0.59511, -0.07611,
                   0.01232]])
    doc = parts_scene(1477, None, 3, "table")
    plane = np.asarray(doc["support_plane"], float)
    obj = true_object(scene_from_dict(doc).solid, plane)
    plan = G.plan_grasps(X, PANDA, plane, {"confidence": 0.25})
    assert len(plan.grasps) >= 4 and all(gr["part"] == 0 for gr in plan.grasps)
    assert all(judge_record(obj, PANDA, gr)["ok"] for gr in plan.grasps)
    assert 0.3 < plan.grasps[0]["quality"] < 0.5     # 0.338: the confidence of 0.25 caps it
    monkeypatch.setattr(G, "MOVE_SIDE", (0.25, 0.5, 0.75))
    assert not G.plan_grasps(X, PANDA, plane, {"confidence": 0.25}).grasps


def test_one_part_plan_is_the_same_as_a_stack_of_one():
    x = box_x((0.06, 0.04, 0.10))
    a, b = G.plan_grasps(x, PANDA, TABLE, CONFIDENT), G.plan_grasps(x[None], PANDA, TABLE, CONFIDENT)
    assert a.rejected == b.rejected and len(a.grasps) == len(b.grasps)
    for ga, gb in zip(a.grasps, b.grasps):
        assert "part" not in gb and ga["quality"] == gb["quality"]
        np.testing.assert_array_equal(ga["world_from_grasp"], gb["world_from_grasp"])


def test_cli_grasp_on_several_parts_names_each_grasps_part(tmp_path):
    from stages.formats.superquadric_file import superquadric_document

    _, X = _mug()
    sq_path = tmp_path / "superquadric.json"
    write_json(sq_path, superquadric_document(X, labels=["body", "handle"]))
    out = tmp_path / "grasps.json"
    r = CliRunner().invoke(cli, ["grasp", str(sq_path), "-o", str(out), "--support-plane", "0,0,1,0", "--top", "4"])
    assert r.exit_code == 0, r.output
    doc = read_json(out, "grasps")
    assert len(doc["superquadric"]["parts"]) == 2 and doc["superquadric"]["params"] == doc["superquadric"]["parts"][0]
    assert len(doc["grasps"]) == 4 and all(g["part"] in (0, 1) for g in doc["grasps"])
