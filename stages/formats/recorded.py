"""``capture --from-dir``: views.json from recorded images and poses or camera matrices.

Four kinds of folder (``RECORDED_KINDS``, a registry: ``register_kind`` adds one),
found by their files (``kind="auto"``) or named:

- ``poses``: images plus robot flange poses (``--poses``: 4x4 per line, E6POS per
  line, or a views.json; read by ``stages.formats.robot_poses``) with ``camera.json`` and
  ``handeye.json``: ``world_from_camera = world_from_base @ base_from_flange @
  flange_from_camera``. Images pair with poses in name order.
- ``middlebury``: a ``*_par.txt`` (first line the view count, then per line
  ``name k11..k33 r11..r33 t1 t2 t3``); the projection is ``K [R | t]``, so
  ``camera_from_world = [R | t]``.
- ``projections``: a 3x4 projection matrix per image, decomposed into K and the
  pose (RQ): a sidecar ``IMAGE.P`` / ``STEM.P`` / ``STEM.txt`` next to the image, or
  the PMVS layout ``txt/STEM.txt`` + ``visualize/STEM.jpg`` (an optional
  ``CONTOUR`` line first).
- ``colmap``: a COLMAP model, text (``cameras.txt`` + ``images.txt``) or binary
  (``cameras.bin`` + ``images.bin``), in the folder or ``sparse/0``, images in
  ``--images`` or ``images/``. COLMAP puts pixel (0, 0)'s
  corner at the origin; we put its centre there, so ``c -= 0.5``.

``select`` names a file listing the images to use (one name per line, e.g.
Middlebury's ``*_good_silhouette_images.txt``). The images are referenced where
they are, not copied.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.errors import ShapesilError
from stages.formats.fileformats import read_text
from stages.formats.viewset import View, ViewSet
from stages.geometry.camera_model import Camera
from stages.geometry.poses import check_rigid, invert, make_transform

log = logging.getLogger("shapesil")

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")


# --- small helpers -----------------------------------------------------------------

def _image_size(path):
    import cv2

    path = Path(path)
    if not path.is_file():
        raise ShapesilError(f"{path}: no such image")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ShapesilError(f"{path}: not a readable image")
    return img.shape[1], img.shape[0]


def _pose_from_Rt(R, t, what):
    """world_from_camera from camera_from_world = [R | t], R checked and re-orthonormalized."""
    T = make_transform(np.asarray(R, float), np.asarray(t, float))
    T = check_rigid(T, what, tol=1e-4)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = U @ Vt
    return invert(T)


def _images_in(folder):
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file())


def read_selection(path):
    """Image names listed one per line (blank lines and # comments skipped)."""
    names = []
    for line in read_text(path, "the selection").splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            names.append(line)
    if not names:
        raise ShapesilError(f"{path}: lists no images")
    return names


def _apply_selection(items, select_path, key=lambda it: it[0]):
    """Keep the items whose image name (or stem) is listed; a listed name not found is an error."""
    if select_path is None:
        return items
    wanted = read_selection(select_path)
    by_name = {}
    for it in items:
        name = Path(key(it)).name
        by_name.setdefault(name, it)
        by_name.setdefault(Path(name).stem, it)
    missing = [w for w in wanted if w not in by_name and Path(w).name not in by_name]
    if missing:
        raise ShapesilError(f"{select_path}: lists {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}, "
                            "not among the folder's views")
    out = []
    for w in wanted:
        it = by_name.get(w, by_name.get(Path(w).name))
        if it not in out:
            out.append(it)
    return out


def _unique_names(paths):
    stems = [Path(p).stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    return [f"{i:03d}_{s}" for i, s in enumerate(stems)]


# --- Middlebury ---------------------------------------------------------------------

def read_middlebury(par_path):
    """[(image name, K (3, 3), world_from_camera (4, 4))] from a Middlebury ``*_par.txt``."""
    par_path = Path(par_path)
    lines = [ln.strip() for ln in read_text(par_path, "camera parameters").splitlines() if ln.strip()]
    if not lines:
        raise ShapesilError(f"{par_path}: empty")
    try:
        count = int(lines[0])
    except ValueError:
        raise ShapesilError(f"{par_path}: line 1: expected the number of views, got {lines[0][:40]!r}") from None
    rows = []
    for n, line in enumerate(lines[1:], start=2):
        parts = line.split()
        if len(parts) != 22:
            raise ShapesilError(f"{par_path}: line {n}: expected an image name and 21 numbers (K, R, t), got {len(parts)} fields")
        try:
            v = np.array([float(x) for x in parts[1:]])
        except ValueError:
            raise ShapesilError(f"{par_path}: line {n}: non-numeric camera parameters") from None
        if not np.all(np.isfinite(v)):
            raise ShapesilError(f"{par_path}: line {n}: non-finite camera parameters")
        K, R, t = v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:21]
        rows.append((parts[0], K, _pose_from_Rt(R, t, f"{par_path}: line {n}: R")))
    if len(rows) != count:
        raise ShapesilError(f"{par_path}: says {count} views but has {len(rows)} lines of parameters")
    return rows


def _middlebury_views(folder, par_path, select):
    rows = _apply_selection(read_middlebury(par_path), select)
    views = []
    for name, K, wfc in rows:
        img = folder / name
        w, h = _image_size(img)
        cam = Camera.checked(w, h, K, None, f"{par_path}: {name} K")
        views.append(View(Path(name).stem, cam, wfc, img))
    return views, {"par_file": str(par_path)}


# --- 3x4 projection matrices -----------------------------------------------------------

def decompose_projection(P, what="projection matrix"):
    """(K (3, 3), world_from_camera (4, 4)) from a 3x4 ``P = s K [R | t]`` (any scale and sign)."""
    from scipy.linalg import rq

    P = np.asarray(P, float).reshape(3, 4)
    if not np.all(np.isfinite(P)):
        raise ShapesilError(f"{what}: non-finite numbers")
    M = P[:, :3]
    if abs(np.linalg.det(M)) < 1e-12 * max(1.0, np.abs(M).max()) ** 3:
        raise ShapesilError(f"{what}: its left 3x3 is singular (not a finite camera)")
    if np.linalg.det(M) < 0:   # P is defined up to scale: pick the sign that makes R a rotation
        P = -P
        M = -M
    K, R = rq(M)
    S = np.diag(np.sign(np.diag(K)))
    K, R = K @ S, S @ R            # S @ S = I: positive focal lengths
    t = np.linalg.solve(K, P[:, 3])
    K = K / K[2, 2]
    return K, _pose_from_Rt(R, t, f"{what}: R")


def read_projection_file(path):
    """A 3x4 matrix from a text file with 12 numbers (an optional ``CONTOUR`` word first)."""
    text = read_text(path, "the projection matrix")
    tokens = [t for t in re.split(r"[\s,;]+", text) if t and t.upper() != "CONTOUR"]
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        raise ShapesilError(f"{path}: expected 12 numbers (a 3x4 projection matrix)") from None
    if len(values) != 12:
        raise ShapesilError(f"{path}: expected 12 numbers (a 3x4 projection matrix), got {len(values)}")
    return np.array(values).reshape(3, 4)


def _projection_pairs(folder):
    """[(image path, projection file)] found in ``folder`` (sidecars or the PMVS layout)."""
    pairs = []
    txt, vis = folder / "txt", folder / "visualize"
    if txt.is_dir() and vis.is_dir():
        for img in _images_in(vis):
            p = txt / f"{img.stem}.txt"
            if p.is_file():
                pairs.append((img, p))
        return pairs
    for img in _images_in(folder):
        for cand in (folder / f"{img.name}.P", folder / f"{img.stem}.P", folder / f"{img.stem}.txt"):
            if cand.is_file():
                pairs.append((img, cand))
                break
    return pairs


def _projection_views(folder, select):
    pairs = _apply_selection(_projection_pairs(folder), select, key=lambda it: it[0].name)
    if not pairs:
        raise ShapesilError(f"{folder}: no image has a projection matrix beside it (IMAGE.P, STEM.P, STEM.txt or "
                            "the PMVS txt/ + visualize/ layout)")
    views = []
    for (img, pfile), name in zip(pairs, _unique_names([p[0] for p in pairs])):
        K, wfc = decompose_projection(read_projection_file(pfile), str(pfile))
        w, h = _image_size(img)
        views.append(View(name, Camera.checked(w, h, K, None, f"{pfile}: K"), wfc, img))
    return views, {"projection_files": len(pairs)}


# --- COLMAP -----------------------------------------------------------------------------

def _colmap_lines(path):
    """Non-comment lines; images.txt's empty POINTS2D lines are kept."""
    return [(n, ln.rstrip("\n")) for n, ln in enumerate(read_text(path, "the COLMAP model").splitlines(), start=1)
            if not ln.lstrip().startswith("#")]


def colmap_camera(model, width, height, params, what):
    """Camera for a COLMAP camera model (pixel centres shifted by -0.5 to our convention)."""
    p = list(map(float, params))
    need = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8, "FULL_OPENCV": 12}
    if model not in need:
        raise ShapesilError(f"{what}: camera model {model} is not supported (use SIMPLE_PINHOLE, PINHOLE, "
                            "SIMPLE_RADIAL, RADIAL, OPENCV or FULL_OPENCV with k4 = k5 = k6 = 0)")
    if len(p) != need[model]:
        raise ShapesilError(f"{what}: {model} has {need[model]} parameters, got {len(p)}")
    dist = [0.0] * 5
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        if model == "SIMPLE_RADIAL":
            dist[0] = p[3]
        elif model == "RADIAL":
            dist[0], dist[1] = p[3], p[4]
    else:
        fx, fy, cx, cy = p[:4]
        if model in ("OPENCV", "FULL_OPENCV"):
            dist[:4] = p[4:8]
        if model == "FULL_OPENCV":
            if any(abs(v) > 0 for v in p[9:12]):
                raise ShapesilError(f"{what}: FULL_OPENCV with k4..k6 (the rational model) is not supported")
            dist[4] = p[8]
    K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
    return Camera.checked(int(width), int(height), K, dist, what)


def read_colmap_cameras(path):
    cams = {}
    for n, line in _colmap_lines(path):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 4:
            raise ShapesilError(f"{path}: line {n}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...")
        try:
            cams[int(parts[0])] = colmap_camera(parts[1], int(parts[2]), int(parts[3]), parts[4:], f"{path}: line {n}")
        except ValueError:
            raise ShapesilError(f"{path}: line {n}: malformed camera line") from None
    if not cams:
        raise ShapesilError(f"{path}: no cameras")
    return cams


def _quat_to_R(qw, qx, qy, qz):
    q = np.array([qw, qx, qy, qz], float)
    n = np.linalg.norm(q)
    if not math.isfinite(n) or n < 1e-12:
        raise ShapesilError("zero quaternion")
    w, x, y, z = q / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def read_colmap_images(path):
    """[(name, camera_id, world_from_camera)] in images.txt order (two lines per image)."""
    lines = _colmap_lines(path)
    out = []
    i = 0
    while i < len(lines):
        n, line = lines[i]
        parts = line.split()
        if not parts:          # a stray blank line between images
            i += 1
            continue
        if len(parts) < 10:
            raise ShapesilError(f"{path}: line {n}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
        try:
            q = [float(v) for v in parts[1:5]]
            t = [float(v) for v in parts[5:8]]
            cam_id = int(parts[8])
            R = _quat_to_R(*q)
        except (ValueError, ShapesilError) as exc:
            raise ShapesilError(f"{path}: line {n}: malformed image line ({exc})") from None
        name = " ".join(parts[9:])
        out.append((name, cam_id, _pose_from_Rt(R, t, f"{path}: line {n}")))
        i += 2                 # skip the POINTS2D line (possibly empty)
    if not out:
        raise ShapesilError(f"{path}: no images")
    return out


# COLMAP's binary model (``colmap/src/colmap/scene/reconstruction_io.cc``, little-endian): cameras.bin
# is uint64 count, then per camera int32 id, int32 model id, uint64 width, uint64 height and the
# model's float64 parameters; images.bin is uint64 count, then per image int32 id, float64 qw qx qy
# qz tx ty tz, int32 camera id, the name ending in a NUL byte, uint64 point count and per point
# float64 x, float64 y, int64 point3D id.
COLMAP_MODEL_IDS = {0: "SIMPLE_PINHOLE", 1: "PINHOLE", 2: "SIMPLE_RADIAL", 3: "RADIAL", 4: "OPENCV",
                    5: "OPENCV_FISHEYE", 6: "FULL_OPENCV", 7: "FOV", 8: "SIMPLE_RADIAL_FISHEYE", 9: "RADIAL_FISHEYE",
                    10: "THIN_PRISM_FISHEYE"}
COLMAP_PARAM_COUNTS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8,
                       "OPENCV_FISHEYE": 8, "FULL_OPENCV": 12, "FOV": 5, "SIMPLE_RADIAL_FISHEYE": 4,
                       "RADIAL_FISHEYE": 5, "THIN_PRISM_FISHEYE": 12}


class _Binary:
    """Reads little-endian fields from a file's bytes, naming the file when it ends early."""

    def __init__(self, path):
        self.path, self.at = Path(path), 0
        try:
            self.data = self.path.read_bytes()
        except FileNotFoundError:
            raise ShapesilError(f"{path}: no such file") from None
        except OSError as exc:
            raise ShapesilError(f"{path}: cannot read the COLMAP model ({exc})") from None

    def take(self, fmt):
        import struct

        size = struct.calcsize("<" + fmt)
        if self.at + size > len(self.data):
            raise ShapesilError(f"{self.path}: ends early (byte {self.at} of {len(self.data)}): not a COLMAP binary model")
        out = struct.unpack_from("<" + fmt, self.data, self.at)
        self.at += size
        return out

    def name(self):
        end = self.data.find(b"\0", self.at)
        if end < 0:
            raise ShapesilError(f"{self.path}: an image name without its NUL byte: not a COLMAP binary model")
        out = self.data[self.at:end].decode("utf-8", "replace")
        self.at = end + 1
        return out

    def done(self):
        if self.at != len(self.data):
            raise ShapesilError(f"{self.path}: {len(self.data) - self.at} bytes after the last entry: not a COLMAP "
                                "binary model")


def read_colmap_cameras_bin(path):
    """{camera id: Camera} from a COLMAP ``cameras.bin`` (as ``read_colmap_cameras`` reads cameras.txt)."""
    f = _Binary(path)
    (count,) = f.take("Q")
    cams = {}
    for i in range(count):
        cam_id, model_id, width, height = f.take("iiQQ")
        what = f"{path}: camera {cam_id}"
        if model_id not in COLMAP_MODEL_IDS:
            raise ShapesilError(f"{what}: unknown camera model id {model_id}")
        model = COLMAP_MODEL_IDS[model_id]
        params = f.take("d" * COLMAP_PARAM_COUNTS[model])
        cams[cam_id] = colmap_camera(model, width, height, params, what)
    f.done()
    if not cams:
        raise ShapesilError(f"{path}: no cameras")
    return cams


def read_colmap_images_bin(path):
    """[(name, camera_id, world_from_camera)] from a COLMAP ``images.bin``, in its order."""
    f = _Binary(path)
    (count,) = f.take("Q")
    out = []
    for _ in range(count):
        image_id, qw, qx, qy, qz, tx, ty, tz, cam_id = f.take("idddddddi")
        name = f.name()
        (points,) = f.take("Q")
        if points:
            f.take("ddq" * points)
        try:
            R = _quat_to_R(qw, qx, qy, qz)
        except ShapesilError as exc:
            raise ShapesilError(f"{path}: image {image_id}: {exc}") from None
        out.append((name, cam_id, _pose_from_Rt(R, [tx, ty, tz], f"{path}: image {image_id}")))
    f.done()
    if not out:
        raise ShapesilError(f"{path}: no images")
    return out


COLMAP_MODEL_FILES = {"txt": ("cameras.txt", "images.txt", read_colmap_cameras, read_colmap_images),
                      "bin": ("cameras.bin", "images.bin", read_colmap_cameras_bin, read_colmap_images_bin)}


def find_colmap_model(folder):
    """(model folder, "txt" or "bin") of the COLMAP model in ``folder`` or its sparse/0, or None.
    A folder with both reads the text files (what ``colmap model_converter`` writes for people)."""
    for cand in (folder, folder / "sparse" / "0", folder / "sparse", folder / "colmap" / "sparse" / "0"):
        for form, (cameras, images, _, _) in COLMAP_MODEL_FILES.items():
            if (cand / cameras).is_file() and (cand / images).is_file():
                return cand, form
    return None


def read_colmap_model(model, form):
    """({camera id: Camera}, [(name, camera id, world_from_camera)]) of a model folder's text or binary files."""
    cameras, images, read_cameras, read_images = COLMAP_MODEL_FILES[form]
    return read_cameras(model / cameras), read_images(model / images)


def _colmap_views(folder, images_dir, select):
    found = find_colmap_model(folder)
    if found is None:
        raise ShapesilError(f"{folder}: no COLMAP model (cameras.txt + images.txt, or cameras.bin + images.bin) "
                            "here or in sparse/0")
    model, form = found
    cams, images = read_colmap_model(model, form)
    cameras_file, images_file = COLMAP_MODEL_FILES[form][:2]
    rows = _apply_selection(images, select)
    img_root = Path(images_dir) if images_dir else next(
        (c for c in (folder / "images", folder) if c.is_dir() and any(
            (c / r[0]).is_file() for r in rows)), folder / "images")
    views = []
    for (name, cam_id, wfc), vname in zip(rows, _unique_names([r[0] for r in rows])):
        if cam_id not in cams:
            raise ShapesilError(f"{model / images_file}: image {name!r} uses camera {cam_id}, not in {cameras_file}")
        cam = cams[cam_id]
        img = img_root / name
        w, h = _image_size(img)
        if (w, h) != (cam.width, cam.height):
            raise ShapesilError(f"{img}: image is {w}x{h} but COLMAP camera {cam_id} is {cam.width}x{cam.height}")
        views.append(View(vname, cam, wfc, img))
    return views, {"colmap_model": str(model), "colmap_files": form, "images": str(img_root)}


# --- robot poses + calibration -------------------------------------------------------------

def _poses_views(rec):
    from stages.formats.calibration_files import read_calibration
    from stages.formats.robot_poses import read_poses

    if rec.poses_file is None or rec.intrinsics is None or rec.handeye is None:
        raise ShapesilError("--from-dir with robot poses needs --poses FILE, --intrinsics camera.json and "
                            "--handeye handeye.json")
    calib = read_calibration(rec.intrinsics, rec.handeye)
    if calib.units not in ("m", "mm"):
        raise ShapesilError(f"{rec.handeye}: units {calib.units!r}: poses can be converted to m or mm only")
    poses = read_poses(rec.poses_file, rec.pose_units)
    folder = Path(rec.images) if rec.images else Path(rec.folder)
    if all(p is not None for p in poses.images):
        images = list(poses.images)
    else:
        images = _images_in(folder)
        if not images:
            raise ShapesilError(f"{folder}: no images ({', '.join(IMAGE_EXTENSIONS)})")
    if len(images) != len(poses):
        raise ShapesilError(f"{rec.poses_file}: has {len(poses)} poses but {folder} has {len(images)} images; "
                            "they pair up in name order")
    mats = poses.in_units(calib.units)
    items = _apply_selection(list(zip([str(p) for p in images], mats, poses.labels)), rec.select)
    views = []
    for (img, T, label), name in zip(items, _unique_names([it[0] for it in items])):
        w, h = _image_size(img)
        if (w, h) != (calib.camera.width, calib.camera.height):
            raise ShapesilError(f"{img}: image is {w}x{h} but {rec.intrinsics} is for "
                                f"{calib.camera.width}x{calib.camera.height}")
        wfc = calib.world_from_base @ T @ calib.flange_from_camera
        views.append(View(name, calib.camera, wfc, Path(img), None, {"base_from_flange": T.tolist(), "pose_source": label}))
    return views, {"poses_file": str(rec.poses_file), "camera": str(rec.intrinsics), "handeye": str(rec.handeye)}, calib.units


# --- the kinds, and the entry ----------------------------------------------------------------

@dataclass
class RecordedCapture:
    """What ``capture --from-dir`` reads: a folder of recorded images, how their cameras are given
    (``kind``: "auto" or one of ``RECORDED_KINDS``) and the files each kind needs (see the module
    docstring)."""

    folder: Path
    kind: str = "auto"
    select: Path | None = None
    units: str | None = None
    poses_file: Path | None = None
    pose_units: str | None = None
    intrinsics: Path | None = None
    handeye: Path | None = None
    images: Path | None = None


@dataclass(frozen=True)
class RecordedKind:
    """One kind of recorded folder: how to tell it (``detect(folder, rec) -> bool``), what it is
    (``describe``, for messages) and how to read it (``load(folder, rec) -> (views, info, units or None)``)."""

    name: str
    describe: str
    detect: object
    load: object


RECORDED_KINDS = {}   # name -> RecordedKind, in the order auto-detection tries them (as trimesh's loaders)


def register_kind(name, describe, detect, load):
    """Add a kind of recorded folder (see ``RecordedKind``)."""
    if name in RECORDED_KINDS or name == "auto":
        raise ValueError(f"recorded kind {name!r} is registered already")
    RECORDED_KINDS[name] = RecordedKind(name, describe, detect, load)


def _load_middlebury(folder, rec):
    pars = sorted(folder.glob("*_par.txt"))
    if len(pars) != 1:
        raise ShapesilError(f"{folder}: expected one *_par.txt, found {len(pars)}")
    return (*_middlebury_views(folder, pars[0], rec.select), None)


register_kind("poses", "images with robot flange poses (--poses, --intrinsics, --handeye)",
              lambda folder, rec: rec.poses_file is not None, lambda folder, rec: _poses_views(rec))
register_kind("middlebury", "a Middlebury *_par.txt", lambda folder, rec: bool(list(folder.glob("*_par.txt"))),
              _load_middlebury)
register_kind("colmap", "a COLMAP model (cameras.txt/images.txt or cameras.bin/images.bin)",
              lambda folder, rec: find_colmap_model(folder) is not None,
              lambda folder, rec: (*_colmap_views(folder, rec.images, rec.select), None))
register_kind("projections", "a 3x4 projection matrix beside each image",
              lambda folder, rec: bool(_projection_pairs(folder)),
              lambda folder, rec: (*_projection_views(folder, rec.select), None))


def detect_kind(folder, rec):
    found = [k.name for k in RECORDED_KINDS.values() if k.detect(folder, rec)]
    if not found:
        raise ShapesilError(f"{folder}: cannot tell how its cameras are given: none of "
                            + "; ".join(k.describe for k in RECORDED_KINDS.values()))
    if len(found) > 1 and found[0] != "poses":
        raise ShapesilError(f"{folder}: holds cameras of several kinds ({', '.join(found)}); choose one with --kind")
    return found[0]


def views_from_dir(rec):
    """(ViewSet, info) for a RecordedCapture."""
    folder = Path(rec.folder)
    if not folder.is_dir():
        raise ShapesilError(f"{folder}: no such folder")
    kind = detect_kind(folder, rec) if rec.kind == "auto" else rec.kind
    if kind not in RECORDED_KINDS:
        raise ShapesilError(f"--kind {kind!r}: unknown (auto, {', '.join(RECORDED_KINDS)})")
    views, info, units = RECORDED_KINDS[kind].load(folder, rec)
    if units is None:
        units = rec.units or "m"
    elif rec.units and rec.units != units:
        raise ShapesilError(f"--units {rec.units}: the poses are expressed in {rec.handeye}'s unit, {units}")
    if len(views) < 2:
        raise ShapesilError(f"{folder}: only {len(views)} usable view(s); carving needs at least 2")
    info = {"kind": kind, "folder": str(folder), "select": None if rec.select is None else str(rec.select), **info}
    return ViewSet(views, units), info
