"""capture --from-dir: Middlebury *_par.txt, 3x4 projection matrices, COLMAP text models, robot poses."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from shapesil_cli.main import cli
from stages.errors import ShapesilError
from stages.formats.recorded import (
    RECORDED_KINDS,
    RecordedCapture,
    colmap_camera,
    decompose_projection,
    read_colmap_images,
    read_middlebury,
    register_kind,
    views_from_dir,
)
from stages.formats.viewset import read_views
from stages.geometry.poses import apply, format_e6pos, invert, make_transform, matrix_to_e6pos, rot_x, rot_y, rot_z

DINO_BOX = np.array([[-0.061897, -0.018874, -0.057845], [0.010897, 0.068227, 0.015495]])
TEMPLE_BOX = np.array([[-0.073568, 0.021728, -0.012445], [0.028855, 0.181892, 0.062736]])


def corners(box):
    return np.array([[box[i][0], box[j][1], box[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def random_cameras(n, seed=0):
    """n (K, camera_from_world) pairs looking at the origin from about 1 m."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        K = np.array([[800 + 50 * rng.random(), 0, 159.3 + rng.random()], [0, 810 + 50 * rng.random(), 119.8], [0, 0, 1]])
        R = rot_z(rng.uniform(-3, 3)) @ rot_y(rng.uniform(-0.5, 0.5)) @ rot_x(rng.uniform(2.5, 3.5))
        t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 1.0 + rng.random()])
        out.append((K, make_transform(R, t)))
    return out


def write_images(folder, names, size=(320, 240)):
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        cv2.imwrite(str(folder / n), np.full((size[1], size[0], 3), 90, np.uint8))


# --- Middlebury (real data) -------------------------------------------------------------------

def test_middlebury_dino_good_views(shared_data):
    folder = shared_data / "middlebury" / "dinoSparseRing"
    vs, info = views_from_dir(RecordedCapture(folder, select=folder / "dinoSR_good_silhouette_images.txt"))
    assert info["kind"] == "middlebury" and vs.units == "m"
    assert len(vs) == 15 and "dinoSR0006" not in [v.name for v in vs.views]
    rows = {name: (K, wfc) for name, K, wfc in read_middlebury(folder / "dinoSR_par.txt")}
    for v in vs.views:
        K, wfc = rows[v.name + ".png"]
        assert (v.camera.width, v.camera.height) == (640, 480) and np.allclose(v.camera.K, K)
        assert np.allclose(v.world_from_camera, wfc)
        # the object's box is in front of every camera and its centre lands in the image
        pc = apply(v.camera_from_world, corners(DINO_BOX))
        assert (pc[:, 2] > 0.4).all()
        u, w = v.camera.project(apply(v.camera_from_world, DINO_BOX.mean(0)[None]))[0]
        assert 0 < u < 640 and 0 < w < 480


def test_middlebury_par_line_matches_the_readme_projection(shared_data):
    """K [R | t] from the file's first line, applied by hand, equals our camera's projection."""
    par = shared_data / "middlebury" / "templeSparseRing" / "templeSR_par.txt"
    first = par.read_text().splitlines()[1].split()
    v = np.array([float(x) for x in first[1:]])
    K, R, t = v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:]
    X = TEMPLE_BOX.mean(0)
    p = K @ (R @ X + t)
    vs, _ = views_from_dir(RecordedCapture(par.parent))
    assert len(vs) == 16
    view = vs.views[0]
    assert np.allclose(view.camera.project(apply(view.camera_from_world, X[None]))[0], p[:2] / p[2], atol=1e-6)


def test_middlebury_errors(tmp_path):
    write_images(tmp_path, ["a.png", "b.png"])
    line = "a.png " + " ".join(["1", "0", "160", "0", "1", "120", "0", "0", "1"] + ["1", "0", "0", "0", "1", "0", "0", "0", "1"] + ["0", "0", "1"])
    (tmp_path / "x_par.txt").write_text(f"3\n{line}\n{line.replace('a.png', 'b.png')}\n")
    with pytest.raises(ShapesilError, match=r"x_par.txt: says 3 views but has 2 lines"):
        views_from_dir(RecordedCapture(tmp_path))
    (tmp_path / "x_par.txt").write_text(f"2\n{line}\nb.png 1 2 3\n")
    with pytest.raises(ShapesilError, match=r"x_par.txt: line 3: expected an image name and 21 numbers"):
        views_from_dir(RecordedCapture(tmp_path))
    bad_r = line.replace(" 1 0 0 0 1 0 0 0 1 ", " 1 0 0 0 2 0 0 0 1 ")
    (tmp_path / "x_par.txt").write_text(f"1\n{bad_r}\n")
    with pytest.raises(ShapesilError, match=r"line 2: R: rotation is not orthonormal"):
        views_from_dir(RecordedCapture(tmp_path))
    (tmp_path / "x_par.txt").write_text(f"2\n{line}\n{line.replace('a.png', 'c.png')}\n")
    with pytest.raises(ShapesilError, match=r"c.png: no such image"):
        views_from_dir(RecordedCapture(tmp_path))
    (tmp_path / "x_par.txt").write_text(f"2\n{line}\n{line.replace('a.png', 'b.png')}\n")
    (tmp_path / "sel.txt").write_text("a.png\nz.png\n")
    with pytest.raises(ShapesilError, match=r"sel.txt: lists z.png, not among the folder's views"):
        views_from_dir(RecordedCapture(tmp_path, select=tmp_path / "sel.txt"))
    (tmp_path / "sel.txt").write_text("a\n")
    with pytest.raises(ShapesilError, match=r"only 1 usable view\(s\); carving needs at least 2"):
        views_from_dir(RecordedCapture(tmp_path, select=tmp_path / "sel.txt"))


# --- projection matrices ----------------------------------------------------------------------

def test_decompose_projection_any_scale_and_sign():
    for K, cfw in random_cameras(6, seed=1):
        K = K.copy()
        K[0, 1] = 0.7                                  # skew survives too
        P = K @ cfw[:3]
        for s in (1.0, -2.5, 1e-3):
            K2, wfc = decompose_projection(s * P)
            assert np.allclose(K2, K, rtol=1e-9, atol=1e-9)
            assert np.allclose(invert(wfc), cfw, atol=1e-9)


def test_decompose_projection_rejects_a_singular_matrix():
    with pytest.raises(ShapesilError, match="singular"):
        decompose_projection(np.hstack([np.zeros((3, 3)), np.ones((3, 1))]), "p")


def test_projection_sidecars_and_pmvs_layout(tmp_path):
    cams = random_cameras(3, seed=2)
    side = tmp_path / "side"
    write_images(side, ["im0.png", "im1.png", "im2.png"])
    for i, (K, cfw) in enumerate(cams):
        P = -3.0 * K @ cfw[:3]
        name = [f"im{i}.png.P", f"im{i}.P", f"im{i}.txt"][i]
        (side / name).write_text("\n".join(" ".join(f"{v:.17g}" for v in row) for row in P) + "\n")
    vs, info = views_from_dir(RecordedCapture(side))
    assert info["kind"] == "projections" and [v.name for v in vs.views] == ["im0", "im1", "im2"]
    for v, (K, cfw) in zip(vs.views, cams):
        assert np.allclose(v.camera.K, K) and np.allclose(v.camera_from_world, cfw, atol=1e-9)

    pmvs = tmp_path / "pmvs"
    write_images(pmvs / "visualize", ["00000000.jpg", "00000001.jpg"])
    (pmvs / "txt").mkdir()
    for i, (K, cfw) in enumerate(cams[:2]):
        P = K @ cfw[:3]
        (pmvs / "txt" / f"{i:08d}.txt").write_text("CONTOUR\n" + "\n".join(" ".join(f"{v:.17g}" for v in r) for r in P))
    vs, _ = views_from_dir(RecordedCapture(pmvs))
    assert len(vs) == 2 and np.allclose(vs.views[1].camera_from_world, cams[1][1], atol=1e-9)
    (pmvs / "txt" / "00000001.txt").write_text("CONTOUR\n1 2 3\n")
    with pytest.raises(ShapesilError, match=r"00000001.txt: expected 12 numbers .*got 3"):
        views_from_dir(RecordedCapture(pmvs))


# --- COLMAP --------------------------------------------------------------------------------------

def _quat(R):
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return w, x, y, z


def write_colmap(folder, cams, models):
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    for i, ((K, _), model) in enumerate(zip(cams, models), start=1):
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
        params = {"PINHOLE": [fx, fy, cx, cy], "SIMPLE_PINHOLE": [fx, cx, cy], "SIMPLE_RADIAL": [fx, cx, cy, -0.02],
                  "OPENCV": [fx, fy, cx, cy, -0.1, 0.01, 0.001, -0.002]}[model]
        lines.append(f"{i} {model} 320 240 " + " ".join(f"{p:.17g}" for p in params))
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)"]
    for i, (_, cfw) in enumerate(cams, start=1):
        q = _quat(cfw[:3, :3])
        lines.append(f"{i} " + " ".join(f"{v:.17g}" for v in (*q, *cfw[:3, 3])) + f" {i} img{i}.png")
        lines.append("10.5 20.25 -1 30 40 7" if i == 2 else "")
    (folder / "images.txt").write_text("\n".join(lines) + "\n")


def test_colmap_text_model(tmp_path):
    cams = random_cameras(3, seed=3)
    write_colmap(tmp_path / "sparse" / "0", cams, ["PINHOLE", "SIMPLE_RADIAL", "OPENCV"])
    write_images(tmp_path / "images", ["img1.png", "img2.png", "img3.png"])
    vs, info = views_from_dir(RecordedCapture(tmp_path))
    assert info["kind"] == "colmap" and [v.name for v in vs.views] == ["img1", "img2", "img3"]
    for v, (K, cfw) in zip(vs.views, cams):
        assert v.camera.K[0, 2] == pytest.approx(K[0, 2]) and v.camera.K[1, 2] == pytest.approx(K[1, 2])
        assert np.allclose(v.camera_from_world, cfw, atol=1e-9)
    assert vs.views[1].camera.dist[0] == pytest.approx(-0.02)
    assert np.allclose(vs.views[2].camera.dist, [-0.1, 0.01, 0.001, -0.002, 0.0])


def test_colmap_camera_models():
    cam = colmap_camera("SIMPLE_PINHOLE", 100, 80, ["90", "50", "40"], "c")
    assert np.allclose(cam.K, [[90, 0, 49.5], [0, 90, 39.5], [0, 0, 1]])
    with pytest.raises(ShapesilError, match="camera model OPENCV_FISHEYE is not supported"):
        colmap_camera("OPENCV_FISHEYE", 100, 80, ["1"] * 8, "c")
    with pytest.raises(ShapesilError, match="PINHOLE has 4 parameters, got 3"):
        colmap_camera("PINHOLE", 100, 80, ["1", "2", "3"], "c")
    with pytest.raises(ShapesilError, match="rational model"):
        colmap_camera("FULL_OPENCV", 100, 80, ["90", "90", "50", "40", "0", "0", "0", "0", "0", "0.1", "0", "0"], "c")


def test_colmap_errors(tmp_path):
    cams = random_cameras(2, seed=4)
    write_colmap(tmp_path, cams, ["PINHOLE", "PINHOLE"])
    write_images(tmp_path / "images", ["img1.png", "img2.png"], size=(300, 240))
    with pytest.raises(ShapesilError, match=r"img1.png: image is 300x240 but COLMAP camera 1 is 320x240"):
        views_from_dir(RecordedCapture(tmp_path))
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 1 9 img1.png\n\n")
    with pytest.raises(ShapesilError, match="uses camera 9, not in cameras.txt"):
        views_from_dir(RecordedCapture(tmp_path, kind="colmap"))
    (tmp_path / "images.txt").write_text("1 1 0 0 x 0 0 1 1 img1.png\n\n")
    with pytest.raises(ShapesilError, match=r"images.txt: line 1: malformed image line"):
        read_colmap_images(tmp_path / "images.txt")
    binary = tmp_path / "bin" / "sparse" / "0"
    binary.mkdir(parents=True)
    (binary / "cameras.bin").write_bytes(b"\0")
    with pytest.raises(ShapesilError, match="no COLMAP model"):          # images.bin missing
        views_from_dir(RecordedCapture(tmp_path / "bin", kind="colmap"))
    (binary / "images.bin").write_bytes(b"\0")
    with pytest.raises(ShapesilError, match=r"cameras.bin: ends early .*not a COLMAP binary model"):
        views_from_dir(RecordedCapture(tmp_path / "bin", kind="colmap"))


# COLMAP's binary model, written here from its documented layout (COLMAP's scripts/python/read_write_model.py
# and src/colmap/scene/reconstruction_io.cc), with nothing of the reader: little-endian; cameras.bin: uint64
# count, per camera int32 id, int32 model id, uint64 width, uint64 height, float64 params; images.bin: uint64
# count, per image int32 id, 7 float64 (qw qx qy qz tx ty tz), int32 camera id, NUL-terminated name, uint64
# number of 2D points, each float64 x, float64 y, int64 point3D id.
COLMAP_IDS = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "RADIAL": 3, "OPENCV": 4, "OPENCV_FISHEYE": 5}


def write_colmap_binary(folder, text_folder):
    """cameras.bin / images.bin with the content of a text model written by ``write_colmap``."""
    import struct

    folder.mkdir(parents=True, exist_ok=True)
    cams = [ln.split() for ln in (text_folder / "cameras.txt").read_text().splitlines() if ln and ln[0] != "#"]
    out = struct.pack("<Q", len(cams))
    for c in cams:
        out += struct.pack("<iiQQ", int(c[0]), COLMAP_IDS[c[1]], int(c[2]), int(c[3]))
        out += struct.pack(f"<{len(c) - 4}d", *map(float, c[4:]))
    (folder / "cameras.bin").write_bytes(out)
    lines = [ln for ln in (text_folder / "images.txt").read_text().split("\n") if not ln.startswith("#")]
    images = [(lines[i].split(), lines[i + 1].split()) for i in range(0, len(lines) - 1, 2)]
    out = struct.pack("<Q", len(images))
    for head, pts in images:
        out += struct.pack("<i7di", int(head[0]), *map(float, head[1:8]), int(head[8]))
        out += " ".join(head[9:]).encode() + b"\0"
        out += struct.pack("<Q", len(pts) // 3)
        for k in range(0, len(pts), 3):
            out += struct.pack("<ddq", float(pts[k]), float(pts[k + 1]), int(pts[k + 2]))
    (folder / "images.bin").write_bytes(out)


def test_colmap_binary_model_reads_as_the_text_one(tmp_path):
    cams = random_cameras(3, seed=5)
    write_colmap(tmp_path / "text" / "sparse" / "0", cams, ["PINHOLE", "SIMPLE_RADIAL", "OPENCV"])
    write_colmap_binary(tmp_path / "bin" / "sparse" / "0", tmp_path / "text" / "sparse" / "0")
    for d in ("text", "bin"):
        write_images(tmp_path / d / "images", ["img1.png", "img2.png", "img3.png"])
    text, tinfo = views_from_dir(RecordedCapture(tmp_path / "text"))
    binary, binfo = views_from_dir(RecordedCapture(tmp_path / "bin"))
    assert binfo["kind"] == "colmap" and binfo["colmap_files"] == "bin" and tinfo["colmap_files"] == "txt"
    assert [v.name for v in binary.views] == [v.name for v in text.views] == ["img1", "img2", "img3"]
    for b, t, (K, cfw) in zip(binary.views, text.views, cams):
        assert np.array_equal(b.camera.K, t.camera.K) and np.array_equal(b.camera.dist, t.camera.dist)
        assert np.allclose(b.camera_from_world, cfw, atol=1e-9)
        assert np.array_equal(b.world_from_camera, t.world_from_camera)
    model = tmp_path / "bin" / "sparse" / "0"
    data = (model / "images.bin").read_bytes()
    (model / "images.bin").write_bytes(data[:-5])                        # cut short
    with pytest.raises(ShapesilError, match=r"images.bin: ends early"):
        views_from_dir(RecordedCapture(tmp_path / "bin"))
    (model / "images.bin").write_bytes(data + b"\0\0")                  # trailing bytes
    with pytest.raises(ShapesilError, match=r"images.bin: 2 bytes after the last entry"):
        views_from_dir(RecordedCapture(tmp_path / "bin"))


def test_recorded_kinds_are_a_registry(tmp_path):
    """The kinds ``--kind`` offers and auto-detection tries are the registry's; a new kind plugs in."""
    assert list(RECORDED_KINDS) == ["poses", "middlebury", "colmap", "projections"]
    res = CliRunner().invoke(cli, ["capture", "--help"])
    assert "auto|poses|middlebury|colmap|projections" in res.output
    with pytest.raises(ShapesilError, match=r"none of images with robot flange poses .*a Middlebury \*_par.txt"):
        views_from_dir(RecordedCapture(tmp_path))
    cams = random_cameras(2, seed=6)

    def load(folder, rec):
        from stages.formats.viewset import View
        from stages.geometry.camera_model import Camera

        views = [View(f"v{i}", Camera.checked(320, 240, K, None, "test"), invert(cfw)) for i, (K, cfw) in enumerate(cams)]
        return views, {"note": "test kind"}, "mm"

    register_kind("test-kind", "a test.kind file", lambda folder, rec: (folder / "test.kind").is_file(), load)
    try:
        (tmp_path / "test.kind").write_text("")
        vs, info = views_from_dir(RecordedCapture(tmp_path))
        assert info["kind"] == "test-kind" and info["note"] == "test kind" and vs.units == "mm" and len(vs) == 2
        with pytest.raises(ValueError, match="registered already"):
            register_kind("colmap", "again", None, None)
    finally:
        RECORDED_KINDS.pop("test-kind")


# --- robot poses + calibration --------------------------------------------------------------------

def test_robot_poses_with_calibration(tmp_path):
    from stages.formats.fileformats import write_json

    K = [[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]]
    write_json(tmp_path / "camera.json", {"format": "shapesil.camera/1", "width": 320, "height": 240, "K": K,
                                          "dist": [0.0] * 5})
    fc = make_transform(rot_z(math.radians(90)), [0.04, 0.0, 0.08])
    wfb = make_transform(rot_z(0.2), [1.0, 2.0, 0.0])
    write_json(tmp_path / "handeye.json", {"format": "shapesil.handeye/1", "units": "m",
                                           "flange_from_camera": fc.tolist(), "world_from_base": wfb.tolist()})
    bffs = [make_transform(rot_x(math.pi) @ rot_z(a), [0.5 + 0.1 * a, -0.2, 0.6]) for a in (0.0, 0.5, 1.0)]
    (tmp_path / "poses.txt").write_text("\n".join(
        f"DECL E6POS P{i}=" + format_e6pos({**matrix_to_e6pos(T, 1e-3), "S": 2, "T": 35}, 6) for i, T in enumerate(bffs)))
    write_images(tmp_path / "shots", ["a.png", "b.png", "c.png"])
    rec = RecordedCapture(tmp_path / "shots", poses_file=tmp_path / "poses.txt", intrinsics=tmp_path / "camera.json",
                          handeye=tmp_path / "handeye.json")
    vs, info = views_from_dir(rec)
    assert info["kind"] == "poses" and vs.units == "m"
    for v, T in zip(vs.views, bffs):
        assert np.allclose(v.world_from_camera, wfb @ T @ fc, atol=1e-8)
        assert np.allclose(v.extra["base_from_flange"], T, atol=1e-8)
    (tmp_path / "shots" / "d.png").write_bytes((tmp_path / "shots" / "a.png").read_bytes())
    with pytest.raises(ShapesilError, match=r"poses.txt: has 3 poses but .*shots has 4 images"):
        views_from_dir(rec)
    with pytest.raises(ShapesilError, match="needs --poses FILE, --intrinsics camera.json and --handeye"):
        views_from_dir(RecordedCapture(tmp_path / "shots", kind="poses", poses_file=tmp_path / "poses.txt"))


def test_a_robot_capture_folder_can_be_rebuilt_from_its_own_views_json(tmp_path):
    """views.json as a poses file: the images recorded beside the poses are used."""
    from stages.formats.fileformats import write_json

    K = [[300.0, 0.0, 79.5], [0.0, 300.0, 59.5], [0.0, 0.0, 1.0]]
    write_json(tmp_path / "camera.json", {"format": "shapesil.camera/1", "width": 160, "height": 120, "K": K})
    write_json(tmp_path / "handeye.json", {"format": "shapesil.handeye/1", "units": "mm",
                                           "flange_from_camera": np.eye(4).tolist()})
    write_images(tmp_path / "cap" / "images", ["v0.png", "v1.png"], size=(160, 120))
    views = [{"name": f"v{i}", "image": f"images/v{i}.png", "camera": {"width": 160, "height": 120, "K": K},
              "world_from_camera": make_transform(rot_x(math.pi), [500.0 + i, 0.0, 600.0]).tolist(),
              "base_from_flange": make_transform(rot_x(math.pi), [500.0 + i, 0.0, 600.0]).tolist()} for i in range(2)]
    write_json(tmp_path / "cap" / "views.json", {"format": "shapesil.views/1", "units": "mm", "views": views})
    vs, _ = views_from_dir(RecordedCapture(tmp_path / "cap", kind="poses", poses_file=tmp_path / "cap" / "views.json",
                                           intrinsics=tmp_path / "camera.json", handeye=tmp_path / "handeye.json"))
    assert [v.image.name for v in vs.views] == ["v0.png", "v1.png"] and vs.units == "mm"
    assert vs.views[1].world_from_camera[0, 3] == pytest.approx(501.0)


# --- detection and the command ------------------------------------------------------------------

def test_kind_detection(tmp_path):
    with pytest.raises(ShapesilError, match="cannot tell how its cameras are given"):
        views_from_dir(RecordedCapture(tmp_path))
    cams = random_cameras(2)
    write_images(tmp_path, ["a.png", "b.png"])
    for n, (K, cfw) in zip("ab", cams):
        (tmp_path / f"{n}.P").write_text(" ".join(map(str, (K @ cfw[:3]).ravel())))
    write_colmap(tmp_path, cams, ["PINHOLE", "PINHOLE"])
    with pytest.raises(ShapesilError, match=r"holds cameras of several kinds \(colmap, projections\); choose one with --kind"):
        views_from_dir(RecordedCapture(tmp_path))
    assert views_from_dir(RecordedCapture(tmp_path, kind="projections"))[1]["kind"] == "projections"
    with pytest.raises(ShapesilError, match="no such folder"):
        views_from_dir(RecordedCapture(tmp_path / "nope"))


def test_from_dir_command(shared_data, tmp_path):
    folder = shared_data / "middlebury" / "dinoSparseRing"
    out = tmp_path / "dino"
    args = ["capture", "--from-dir", str(folder), "--select", str(folder / "dinoSR_good_silhouette_images.txt"),
            "-o", str(out)]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == str(out / "views.json")
    assert "15 views from" in res.stderr
    vs = read_views(out / "views.json")
    assert len(vs) == 15 and all(v.image.is_file() for v in vs.views)
    doc = json.loads((out / "views.json").read_text())
    assert doc["capture"]["kind"] == "middlebury" and doc["views"][0]["image"].endswith("dinoSR0001.png")
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 1 and "already exists and is not empty (use --overwrite" in res.stderr
    assert CliRunner().invoke(cli, args + ["--overwrite"]).exit_code == 0
    res = CliRunner().invoke(cli, ["capture", "--from-dir", str(tmp_path / "nothing"), "-o", str(tmp_path / "o")])
    assert res.exit_code == 1 and "nothing: no such folder" in res.stderr and "Traceback" not in res.output
    assert not (tmp_path / "o").exists()


# --- acceptance: Middlebury photographs -> capture --from-dir -> reconstruct, all defaults -------

@pytest.mark.slow
@pytest.mark.parametrize("name,box,select", [
    ("dinoSparseRing", DINO_BOX, "dinoSR_good_silhouette_images.txt"),
    ("templeSparseRing", TEMPLE_BOX, None),
])
def test_acceptance_middlebury_bounding_box(shared_data, tmp_path, name, box, select):
    """The default path on real photographs (capture --from-dir, reconstruct with no options): the carved
    cloud's box encloses the README's tight box (no side more than 2 mm inside) and exceeds it by at
    most 15 mm on every side. Measured: dino -0.8 / +7.0 mm, temple -1.2 / +9.6 mm (the carve's 1 px
    tolerance, two of 15-16 views allowed to disagree, rays sent to the hull's thin tips)."""
    from stages.formats.fileformats import read_ply

    folder = shared_data / "middlebury" / name
    runner = CliRunner()
    cap = ["capture", "--from-dir", str(folder), "-o", str(tmp_path / "cap")]
    if select:
        cap += ["--select", str(folder / select)]
    steps = [cap, ["reconstruct", str(tmp_path / "cap"), "-o", str(tmp_path / "out")]]
    for step in steps:
        res = runner.invoke(cli, step, catch_exceptions=False)
        assert res.exit_code == 0, f"{step[0]}: {res.output}"
    assert len(read_views(tmp_path / "out" / "views.json")) == (15 if select else 16)
    pts, _ = read_ply(tmp_path / "out" / "cloud.ply")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    outside_lo = (box[0] - lo) * 1000.0     # mm the cloud's box extends beyond the tight box (negative: inside)
    outside_hi = (hi - box[1]) * 1000.0
    print(f"\nacceptance ({name}): margins mm, -x -y -z: {np.round(outside_lo, 2)}, +x +y +z: {np.round(outside_hi, 2)}")
    assert np.all(outside_lo >= -2.0) and np.all(outside_hi >= -2.0)
    assert np.all(outside_lo <= 15.0) and np.all(outside_hi <= 15.0)


def test_from_dir_records_a_support_plane(shared_data, tmp_path):
    folder = shared_data / "middlebury" / "templeSparseRing"
    res = CliRunner().invoke(cli, ["capture", "--from-dir", str(folder), "-o", str(tmp_path / "cap"),
                                   "--support-plane", "0,0,2,0.04"])
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "cap" / "views.json").read_text())
    assert doc["support_plane"] == [0.0, 0.0, 1.0, 0.02]   # normalised: n.x + d = 0 with |n| = 1
    assert np.allclose(read_views(tmp_path / "cap").support_plane, [0, 0, 1, 0.02])
    res = CliRunner().invoke(cli, ["capture", "--from-dir", str(folder), "-o", str(tmp_path / "c2"),
                                   "--support-plane", "0,0,0,1"])
    assert res.exit_code == 2 and "normal" in res.output and not (tmp_path / "c2").exists()
