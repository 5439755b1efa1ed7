"""The report's interactive 3D view: a panel in the run's page that a person can orbit,
pan and zoom (three.js, shipped in ``stages/report_assets/``), with layers to switch
on and off.

``scene_data`` gathers what the panel draws into one JSON-able dict, in the world
frame and the run's units:

* the carved cloud, decimated to ``MAX_POINTS`` (a seeded random subset) and
  quantised to 16 bits per coordinate over its bounding box;
* every superquadric part as a triangle mesh (``stages.geometry.superquadric.mesh``),
  each in its colour from ``stages.palette`` (the pictures' colours), quantised;
* every camera as a frustum from its centre to an image plane at ``FRUSTUM_DEPTH``
  of its distance to the object, the view's image on that plane (undistorted to the
  pinhole model, downscaled to ``IMAGE_WIDTH`` pixels, a JPEG data URI) and the
  silhouette's outline on it (traced, the lens distortion removed, simplified to
  half a pixel);
* the support plane (views.json's, else grasps.json's) and a grid on it, or a
  reference grid under the object when no plane is known; the world axes with
  their length, and the units;
* the top grasps (``stages.grasp_drawing``): fingers, palm, closing line, approach;
* the truth's solid when the run has one.

``panel_html`` writes the panel (the data inlined in a ``<script
type="application/json">``); ``write_assets`` puts the two classic scripts it loads
by a relative path (``three.min.js``, three.js's bundle, and ``view3d.js``, the
viewer) with three.js's licence into a folder beside the page. Classic scripts
rather than ES modules: Chromium blocks module scripts on ``file://`` pages, and the
report must work from the file, offline.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import shutil
from pathlib import Path

import numpy as np

from stages import grasp_drawing
from stages.errors import ShapesilError
from stages.formats.fileformats import read_ply
from stages.formats.superquadric_file import read_superquadric_parts
from stages.geometry import superquadric as sq
from stages.geometry.poses import apply
from stages.palette import part_colour_hex

ASSETS = Path(__file__).resolve().parent / "report_assets"
ASSET_FILES = ("three.min.js", "view3d.js", "LICENSE-three.txt")
ASSETS_DIR = "view3d"          # the folder the assets are written to, beside the page (or the batch index)
MAX_POINTS = 30000             # the cloud drawn: at most this many points
MESH_RESOLUTION = 64           # superquadric meshes (segments around z)
TRUTH_MAX_FACES = 60000        # a truth mesh with more faces is left out (a note says so)
IMAGE_WIDTH = 320              # camera images on the image planes, pixels wide
JPEG_QUALITY = 80
FRUSTUM_DEPTH = 0.3            # image plane at this fraction of the camera's distance to the object
OUTLINE_EPS_PX = 0.5           # silhouette outlines simplified to this, image pixels
TRUTH_COLOUR = "#2e7d32"
SILHOUETTE_COLOUR = "#3cdc3c"  # the pictures' silhouette green (stages.report.SIL_COLOR, BGR)


# --- encoding -------------------------------------------------------------------------------

def _b64(a):
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def quantise(points):
    """(N, 3) points -> {"lo", "step", "n", "data"}: 16-bit little-endian integers over the
    bounding box, base64. The viewer decodes ``lo + step * q``; the error is at most
    step / 2 per coordinate."""
    p = np.asarray(points, float).reshape(-1, 3)
    lo = p.min(axis=0) if len(p) else np.zeros(3)
    hi = p.max(axis=0) if len(p) else np.zeros(3)
    step = np.maximum(hi - lo, 1e-12) / 65535.0
    q = np.clip(np.round((p - lo) / step), 0, 65535).astype("<u2")
    return {"lo": lo.tolist(), "step": step.tolist(), "n": int(len(p)), "data": _b64(q)}


def dequantise(q):
    """The inverse of ``quantise``: (N, 3) float64."""
    u = np.frombuffer(base64.b64decode(q["data"]), dtype="<u2").reshape(-1, 3).astype(float)
    return np.asarray(q["lo"]) + u * np.asarray(q["step"])


def _faces(F):
    F = np.asarray(F).reshape(-1, 3)
    dt = "<u2" if F.size == 0 or F.max() < 65536 else "<u4"
    return {"bits": 16 if dt == "<u2" else 32, "n": int(len(F)), "data": _b64(F.astype(dt))}


def _mesh(V, F):
    return {"V": quantise(V), "F": _faces(F)}


def _r(a, digits=6):
    return np.round(np.asarray(a, float), digits).tolist()


def _nice(v):
    """The 1, 2, 5 x 10^k at or below ``v`` (> 0)."""
    k = math.floor(math.log10(v))
    m = v / 10 ** k
    return (5 if m >= 5 else 2 if m >= 2 else 1) * 10 ** k


def _length_label(v, units):
    if units == "m" and v < 1:
        return f"{v * 1000:g} mm" if v < 0.01 else f"{v * 100:g} cm"
    return f"{v:g} {units}"


# --- the pieces -------------------------------------------------------------------------------

def decimate(points, max_points=MAX_POINTS, seed=0):
    """At most ``max_points`` of (N, 3) ``points``: a seeded random subset, in their order."""
    p = np.asarray(points, float).reshape(-1, 3)
    if len(p) <= max_points:
        return p
    keep = np.sort(np.random.default_rng(seed).choice(len(p), max_points, replace=False))
    return p[keep]


def _jpeg_data_uri(img_bgr):
    import cv2

    ok, buf = cv2.imencode(".jpg", img_bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ShapesilError("could not encode a camera image as JPEG")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def camera_frustum(view, image, silhouette, target, width=IMAGE_WIDTH):
    """One camera for the panel: its centre, the image plane's corners (top-left, top-right,
    bottom-right, bottom-left) at ``FRUSTUM_DEPTH`` of its distance to ``target`` (3,), the
    image on the plane (undistorted, ``width`` pixels wide, a JPEG data URI; the silhouette
    in white when there is no image) and the silhouette's outlines on it (world points)."""
    import cv2

    cam, T = view.camera, view.world_from_camera
    centre = T[:3, 3]
    depth = max(float(np.dot(target - centre, T[:3, 2])), 1e-9) * FRUSTUM_DEPTH
    W, H = cam.width, cam.height
    px = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]])
    K = cam.K
    n = np.column_stack([(px[:, 0] - K[0, 2] - K[0, 1] * (px[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0],
                         (px[:, 1] - K[1, 2]) / K[1, 1]])
    corners = apply(T, np.column_stack([n * depth, np.full(4, depth)]))
    out = {"name": str(view.name), "centre": _r(centre), "corners": _r(corners), "target": _r(target),
           "image": None, "outline": []}
    picture = image if image is not None else (
        np.repeat((silhouette.astype(np.uint8) * 255)[:, :, None], 3, axis=2) if silhouette is not None else None)
    if picture is not None:
        if picture.ndim == 2:
            picture = np.repeat(picture[:, :, None], 3, axis=2)
        if cam.has_distortion:  # the plane is the pinhole model's: take the lens out of the picture
            picture = cv2.undistort(picture, K, np.asarray(cam.dist, float))
        h = max(1, round(width * H / W))
        out["image"] = _jpeg_data_uri(cv2.resize(picture[:, :, :3], (width, h), interpolation=cv2.INTER_AREA))
    if silhouette is not None and silhouette.any():
        contours, _ = cv2.findContours(silhouette.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        for c in contours:
            c = cv2.approxPolyDP(c, OUTLINE_EPS_PX, True).reshape(-1, 2).astype(float)
            if len(c) < 3:
                continue
            xy = cam.pixels_to_normalized(c)
            # a hair in front of the image so the outline is not hidden in it
            d = depth * 0.998
            out["outline"].append(_r(apply(T, np.column_stack([xy * d, np.full(len(xy), d)]))))
    return out


def grasp_geometry(grasp, colour):
    """One grasp for the panel: the gripper (``grasp_drawing.gripper_parts``), the contacts,
    its rank, quality, width and colour."""
    parts = grasp_drawing.gripper_parts(grasp)
    return {"rank": int(grasp["rank"]), "quality": float(grasp["quality"]), "kind": str(grasp.get("kind", "")),
            "width": float(grasp["width"]), "colour": colour, "fingers": _r(parts["fingers"]),
            "palm": _r(parts["palm"]), "closing": _r(parts["closing"]), "approach": _r(parts["approach"]),
            "contacts": _r(grasp["contacts"])}


def _plane_frame(normal):
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = a - n * np.dot(a, n)
    u /= np.linalg.norm(u)
    return n, u, np.cross(n, u)


def ground(centre, radius, plane, lowest, units):
    """The grid (and the support plane when ``plane`` is known) under the object: its
    centre, normal, in-plane axes u, v, half size, the grid's step and its label; and the
    world axes (an origin at the grid's corner, a length and its label)."""
    if plane is not None:
        n, d = np.asarray(plane[:3], float), float(plane[3])
        c = centre - n * (np.dot(n, centre) + d)
    else:
        n = np.array([0.0, 0.0, 1.0])
        c = np.array([centre[0], centre[1], lowest])
    n, u, v = _plane_frame(n)
    step = _nice(radius / 2.5)
    half = step * math.ceil(2.5 * radius / step)
    axis_len = _nice(radius)
    origin = c - half * u - half * v
    return ({"centre": _r(c), "normal": _r(n), "u": _r(u), "v": _r(v), "half": half, "step": step,
             "step_label": _length_label(step, units), "known": plane is not None},
            {"origin": _r(origin), "length": axis_len, "label": _length_label(axis_len, units)})


def scene_data(parts, units="m", views=(), cloud=None, grasps=(), truth=None, plane=None, notes=None):
    """The panel's scene: a JSON-able dict (see the module's docstring).

    parts : (K, 11) superquadric parameter vectors, world frame
    views : (View, image (H, W, 3) BGR or None, silhouette (H, W) bool or None) triples
    cloud : (N, 3) carved points or None
    grasps : drawable grasps (``grasp_drawing.grasps_for_run``), best first
    truth : a ``stages.geometry.solids.Solid`` or None
    plane : (4,) support plane ``[nx, ny, nz, d]`` or None
    """
    notes = notes if notes is not None else []
    X = np.atleast_2d(np.asarray(parts, float))
    meshes = [sq.mesh(x, resolution=MESH_RESOLUTION) for x in X]
    allV = np.concatenate([V for V, _ in meshes])
    lo, hi = allV.min(axis=0), allV.max(axis=0)
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo) / 2) or 1.0
    scene = {"units": units, "centre": _r(centre), "radius": radius,
             "parts": [{"label": f"part {k + 1}", "colour": part_colour_hex(k), **_mesh(V, F)}
                       for k, (V, F) in enumerate(meshes)]}
    lowest = float(lo[2])
    if cloud is not None and len(cloud):
        pts = decimate(cloud)
        scene["cloud"] = {**quantise(pts), "total": int(len(cloud))}
        lowest = min(lowest, float(np.asarray(cloud)[:, 2].min()))
    scene["cameras"] = [camera_frustum(v, img, sil, centre) for v, img, sil in views]
    scene["grasps"] = [grasp_geometry(g, grasp_drawing.COLORS_HEX[k % len(grasp_drawing.COLORS_HEX)])
                       for k, g in enumerate(grasps)]
    if truth is not None:
        V, F = truth.mesh(resolution=MESH_RESOLUTION)
        if len(F) > TRUTH_MAX_FACES:
            notes.append(f"3D view: the truth's mesh has {len(F)} faces (more than {TRUTH_MAX_FACES}): left out")
        else:
            scene["truth"] = {"label": f"truth ({truth.kind})", "colour": TRUTH_COLOUR, **_mesh(V, F)}
    scene["ground"], scene["axes"] = ground(centre, radius, plane, lowest, units)
    scene["silhouette_colour"] = SILHOUETTE_COLOUR
    return scene


# --- the page's part ---------------------------------------------------------------------------

def write_assets(folder):
    """Copy the viewer's scripts and three.js's licence into ``folder``; returns the paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name in ASSET_FILES:
        src = ASSETS / name
        if not src.is_file():
            raise ShapesilError(f"{src}: missing from the installed package (the 3D view's scripts; "
                                "`make three-assets` rebuilds three.min.js)")
        shutil.copyfile(src, folder / name)
        out.append(folder / name)
    return out


def panel_html(scene, assets_href, panel_id="view3d"):
    """The panel: a heading, the canvas's frame (the viewer builds the rest), the scene as
    inline JSON, and the two scripts from ``assets_href`` (a relative URL of the folder)."""
    data = json.dumps(scene, separators=(",", ":")).replace("</", "<\\/")
    href = html.escape(assets_href.rstrip("/"), quote=True)
    pid = html.escape(panel_id, quote=True)
    return (f'<h2 id="{pid}">3D view</h2>'
            '<p class="muted">Drag to orbit, right-drag (or shift-drag) to pan, wheel to zoom; the boxes switch '
            "layers on and off; pick a grasp in the list to highlight it. World frame, units "
            f"{html.escape(scene['units'])}.</p>"
            f'<div class="view3d" data-scene="{pid}-data"><noscript>The 3D view needs JavaScript.</noscript></div>'
            f'<script type="application/json" id="{pid}-data">{data}</script>'
            f'<script src="{href}/three.min.js"></script><script src="{href}/view3d.js"></script>')


def build_panel(inputs, out_dir, grasps=(), assets_dir=None, views=None):
    """The 3D panel of a run (``stages.report.RunInputs``) for a page in ``out_dir``.

    Writes the assets into ``assets_dir`` (default ``out_dir/view3d``) unless they are
    there; returns (the panel's HTML, the files written). Problems with an optional
    input (an image, the truth) become notes in ``inputs.notes``.
    """
    from stages.formats.viewset import read_views

    out_dir = Path(out_dir)
    X, doc = read_superquadric_parts(inputs.superquadric)
    units = doc.get("units", "m")
    triples, plane = [], None
    viewset = views
    if viewset is None and inputs.views is not None:
        viewset = read_views(inputs.views)
    if viewset is not None:
        plane = viewset.support_plane
        for v in viewset.views:
            try:
                sil = v.load_silhouette() if v.silhouette is not None else None
                img = v.load_image() if v.image is not None else None
            except ShapesilError as exc:
                inputs.notes.append(f"3D view: view {v.name!r}: {exc}")
                sil = img = None
            triples.append((v, img, sil))
    cloud = read_ply(inputs.cloud)[0] if inputs.cloud is not None else None
    grasps = [g for g in grasps if g.get("units", units) == units]
    grasps_path = Path(inputs.run_dir) / "grasps.json"
    if plane is None and grasps_path.is_file():  # the plane the grasps were planned on
        from stages.formats.grasps_file import read_grasps
        from stages.geometry.plane import parse_plane

        try:
            gp = read_grasps(grasps_path).get("support_plane")
            plane = parse_plane(gp, f"{grasps_path}: support_plane") if gp is not None else None
        except ShapesilError:
            pass  # grasps_for_run has noted what is wrong with it
    truth = None
    if inputs.truth is not None:
        from stages.formats.solid_file import read_truth

        try:
            truth = read_truth(inputs.truth)[0]
        except ShapesilError as exc:
            inputs.notes.append(f"3D view: the truth is left out: {exc}")
    scene = scene_data(X, units, triples, cloud, grasps, truth, plane, inputs.notes)
    assets_dir = Path(assets_dir) if assets_dir is not None else out_dir / ASSETS_DIR
    files = [] if all((assets_dir / n).is_file() for n in ASSET_FILES) else write_assets(assets_dir)
    href = Path(os.path.relpath(assets_dir, out_dir)).as_posix()
    return panel_html(scene, href), files
