"""The simulator: a scene with known truth rendered into a capture.

A scene (``shapesil.scene/1``) names the object (a superquadric, a box, cylinder,
ellipsoid or sphere by size, a mesh file, or a union of those, in any pose), the
camera (``K`` or a horizontal ``fov_deg``, optional lens distortion) and the viewing
poses (look-at by azimuth, elevation, distance and focus point, or an explicit
``world_from_camera``). ``run_simulate`` writes ``views.json``, rendered images
(the object shaded on a plain background), exact silhouettes and ``truth.json``.

Silhouettes are exact: a pixel is object when its centre sees the object. Convex
solids are projected as the convex hull of their finely tessellated surface in the
undistorted image plane, the hull outline is densified and pushed through the lens
distortion (OpenCV's ``projectPoints``, ``stages.sim.lens``, so the simulator does not
share the camera model the pipeline inverts), and the polygon is scan-converted exactly; other solids are rendered
as the union of their projected triangles.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import ConvexHull

from stages.errors import ShapesilError
from stages.formats.fileformats import (
    atomic_dir,
    check_output,
    format_string,
    read_json,
    resolve,
    safe_file_names,
    write_image,
    write_json,
    write_mask,
)
from stages.formats.solid_file import solid_from_dict
from stages.formats.viewset import View, ViewSet, write_views
from stages.geometry.camera_model import Camera, simple_camera
from stages.geometry.poses import ORTHO_ELEVATION_DEG, apply, check_rigid, invert, orbit_pose
from stages.geometry.rasterize import fill_polygons, fill_triangles
from stages.sim import lens

DEFAULT_RENDER = {
    "style": "plain",            # "plain", or "realistic" (textured background, noise, JPEG: stages.sim.scenery)
    "background": [0, 0, 0],     # RGB 0-255; black matches the thesis's "non-black" segmentation rule
    "color": [200, 30, 30],      # object RGB
    "ambient": 0.35,             # fraction of the colour an unlit face keeps (so no object pixel is black)
    "light": [0.4, -0.3, 1.0],   # world direction towards the light
    "resolution": 192,           # mesh segments around a curved object
    "image_format": "png",       # "png" or "jpg"
    "seed": 0,
}


RENDER_STYLES = ("plain", "realistic")


@dataclass
class Scene:
    solid: object
    camera: Camera
    poses: list          # [(name, world_from_camera)]
    units: str = "m"
    render: dict = field(default_factory=dict)
    doc: dict = field(default_factory=dict)


def camera_from_scene(d, what):
    """A Camera from the scene's camera block (K, or fov_deg with width/height)."""
    d = d or {}
    if "K" in d:
        return Camera.from_dict(d, what)
    width, height = int(d.get("width", 1280)), int(d.get("height", 960))
    return simple_camera(width, height, float(d.get("fov_deg", 50.0)), d.get("dist"))


def poses_from_scene(views, what):
    poses = []
    seen = set()
    for i, v in enumerate(views):
        name = v.get("name", f"view_{i:02d}")
        if name in seen:
            raise ShapesilError(f"{what}: two views are named {name!r}")
        seen.add(name)
        if "world_from_camera" in v:
            T = check_rigid(v["world_from_camera"], f"{what}: view {name!r} world_from_camera")
        else:
            missing = [k for k in ("azimuth_deg", "elevation_deg", "distance") if k not in v]
            if missing:
                raise ShapesilError(f"{what}: view {name!r} needs world_from_camera or azimuth_deg, elevation_deg, distance (missing {', '.join(missing)})")
            T = orbit_pose(v["azimuth_deg"], v["elevation_deg"], v["distance"], v.get("focus", [0, 0, 0]), v.get("roll_deg", 0.0))
        poses.append((name, T))
    return poses


def scene_from_dict(doc, source="scene", base_file=None):
    solid = solid_from_dict(doc["object"], f"{source}: object", base_file)
    camera = camera_from_scene(doc.get("camera"), f"{source}: camera")
    poses = poses_from_scene(doc["views"], source)
    from stages.sim.scenery import REALISTIC_DEFAULTS

    given = doc.get("render") or {}
    unknown = sorted(set(given) - set(DEFAULT_RENDER) - set(REALISTIC_DEFAULTS))
    if unknown:
        raise ShapesilError(f"{source}: render has no key {', '.join(map(repr, unknown))} "
                            f"(known: {', '.join(sorted(set(DEFAULT_RENDER) | set(REALISTIC_DEFAULTS)))})")
    render = {**DEFAULT_RENDER, **given}
    if render["style"] not in RENDER_STYLES:
        raise ShapesilError(f"{source}: render style {render['style']!r} is not one of {', '.join(RENDER_STYLES)}")
    if str(render["image_format"]).lower() not in ("png", "jpg", "jpeg"):
        raise ShapesilError(f"{source}: render image_format {render['image_format']!r} is not png or jpg")
    if render["style"] == "realistic":  # record the realistic look's values actually used
        render = {**DEFAULT_RENDER, **REALISTIC_DEFAULTS, **given}
    if "color" in doc["object"]:
        render["color"] = doc["object"]["color"]
    return Scene(solid, camera, poses, doc.get("units", "m"), render, doc)


def read_scene(path):
    doc = read_json(path, "scene")
    return scene_from_dict(doc, str(path), path)


def scene_files(doc, base_file):
    """The files a scene document reads besides itself (mesh objects' paths)."""
    out, stack = [], [doc.get("object") or {}]
    while stack:
        obj = stack.pop()
        if isinstance(obj, dict):
            if obj.get("type") == "mesh" and isinstance(obj.get("path"), str):
                out.append(resolve(base_file, obj["path"]))
            stack += list(obj.get("parts") or [])
    return out


# --- rendering ---------------------------------------------------------------------

def _camera_points(solid_part, camera_from_world, resolution):
    V, F = solid_part.mesh(resolution)
    Vc = apply(camera_from_world, V)
    if Vc[:, 2].min() <= 1e-9 * max(1.0, float(np.abs(Vc).max())):
        raise ShapesilError("the object is not entirely in front of the camera (a vertex has z <= 0)")
    return Vc, F


def _hull_outline(xy, camera, step_px=1.0):
    """Convex hull of normalized points, densified, in distorted pixels (M, 2)."""
    hull = xy[ConvexHull(xy).vertices]
    if not camera.has_distortion:
        return lens.normalized_to_pixels(camera, hull)
    nxt = np.roll(hull, -1, axis=0)
    seg_px = np.linalg.norm(nxt - hull, axis=1) * camera.focal
    n = np.maximum(1, np.ceil(seg_px / step_px).astype(int))
    t = np.concatenate([np.arange(k) / k for k in n])
    idx = np.repeat(np.arange(len(hull)), n)
    pts = hull[idx] + (nxt[idx] - hull[idx]) * t[:, None]
    return lens.normalized_to_pixels(camera, pts)


def render_silhouette(solid, camera, world_from_camera, resolution=192):
    """(H, W) bool: pixels whose centre sees the solid (lens distortion honoured).

    This is the truth the product is tested against, so it is drawn apart from the
    product's outline (``stages.geometry.outline``) on purpose: any solid through its
    own triangle mesh (a convex part as the hull of its projected vertices, the
    others triangle by triangle), with the lens through OpenCV's ``projectPoints``
    (``stages.sim.lens``); the product traces a superquadric by the touching points of
    its support planes and distorts through ``stages.geometry.camera_model``. Sharing
    either would let an error in it cancel out of every accuracy test.
    """
    cam_from_world = invert(world_from_camera)
    polys, tris = [], []
    for part in solid.parts():
        Vc, F = _camera_points(part, cam_from_world, resolution)
        xy = Vc[:, :2] / Vc[:, 2:3]
        if part.convex:
            polys.append(_hull_outline(xy, camera))
        else:
            tris.append(lens.normalized_to_pixels(camera, xy)[F])
    mask = fill_polygons(polys, camera.width, camera.height)
    if tris:
        mask |= fill_triangles(np.concatenate(tris), camera.width, camera.height)
    return mask


def _shade_layer(solid, camera, world_from_camera, render):
    """BGR float image of the shaded object (painter's order) and its coverage."""
    H, W = camera.height, camera.width
    cam_from_world = invert(world_from_camera)
    eye = world_from_camera[:3, 3]
    light = np.asarray(render["light"], float)
    light /= np.linalg.norm(light)
    ambient = float(render["ambient"])
    tris, shades, depths, colors = [], [], [], []
    base_default = np.asarray(render["color"], float)[::-1]  # RGB -> BGR
    for part in solid.parts():
        V, F = part.mesh(int(render["resolution"]))
        tri = V[F]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        nn = np.linalg.norm(n, axis=1)
        ok = nn > 0
        n[ok] /= nn[ok, None]
        c = tri.mean(axis=1)
        front = ok & (np.einsum("ij,ij->i", n, eye - c) > 0)
        tri, n, c = tri[front], n[front], c[front]
        lam = np.clip(n @ light, 0, 1)
        shade = ambient + (1 - ambient) * lam
        tc = apply(cam_from_world, tri.reshape(-1, 3)).reshape(-1, 3, 3)
        px = lens.normalized_to_pixels(camera, (tc[..., :2] / tc[..., 2:3]).reshape(-1, 2)).reshape(-1, 3, 2)
        base = np.asarray(part.color, float)[::-1] if part.color is not None else base_default
        tris.append(px)
        shades.append(shade)
        depths.append(np.linalg.norm(c - eye, axis=1))
        colors.append(np.repeat(base[None], len(shade), axis=0))
    px = np.concatenate(tris)
    col = np.concatenate(colors) * np.concatenate(shades)[:, None]
    order = np.argsort(-np.concatenate(depths))  # far first
    px, col = px[order], col[order]
    img = np.zeros((H, W, 3), np.uint8)
    covered = np.zeros((H, W), np.uint8)
    q = np.clip(np.round(col), 0, 255).astype(np.int32)
    pts = np.round(px * 16).astype(np.int32)  # 4 fractional bits
    # batch runs of equal colour (a convex object's front faces never overlap, so
    # sorting by colour there is exact; otherwise runs follow the painter's order)
    if len(solid.parts()) == 1 and solid.parts()[0].convex:
        key = q[:, 0] * 65536 + q[:, 1] * 256 + q[:, 2]
        srt = np.argsort(key, kind="stable")
        pts, q, key = pts[srt], q[srt], key[srt]
    else:
        key = q[:, 0] * 65536 + q[:, 1] * 256 + q[:, 2]
    breaks = np.flatnonzero(np.diff(key)) + 1
    for lo, hi in zip(np.concatenate([[0], breaks]), np.concatenate([breaks, [len(key)]])):
        color = tuple(int(v) for v in q[lo])
        cv2.fillPoly(img, list(pts[lo:hi]), color, lineType=cv2.LINE_8, shift=4)
        cv2.fillPoly(covered, list(pts[lo:hi]), 1, lineType=cv2.LINE_8, shift=4)
    return img, covered.astype(bool), base_default * ambient


def render_view(solid, camera, world_from_camera, render=None, rng=None):
    """Render one view: returns (image (H, W, 3) uint8 BGR, exact silhouette (H, W) bool)."""
    render = {**DEFAULT_RENDER, **(render or {})}
    mask = render_silhouette(solid, camera, world_from_camera, int(render["resolution"]))
    shaded, covered, fallback = _shade_layer(solid, camera, world_from_camera, render)
    shaded[mask & ~covered] = np.clip(np.round(fallback), 1, 255).astype(np.uint8)
    if render["style"] == "realistic":
        from stages.sim.scenery import compose_realistic

        rng = rng if rng is not None else np.random.default_rng(int(render.get("seed", 0)))
        image = compose_realistic(shaded, mask, camera, world_from_camera, render, rng)
    else:
        image = np.empty_like(shaded)
        image[:] = np.asarray(render["background"], np.uint8)[::-1]
        image[mask] = np.maximum(shaded[mask], 1)  # object pixels are never pure black
    return image, mask


def truth_dict(solid, units):
    d = {"format": format_string("truth"), "units": units, "object": solid.to_dict(),
         "volume": float(solid.volume), "centre": solid.centre.tolist()}
    eq = solid.equivalent_superquadric()
    if eq is not None:
        from stages.geometry.superquadric import vector_to_params

        d["superquadric"] = vector_to_params(eq)
    return d


def simulate_capture(scene, out_dir, overwrite=False, progress=None):
    """Render every view of ``scene`` into ``out_dir``; returns the views.json path."""
    out_dir = Path(out_dir)
    ext = "jpg" if str(scene.render.get("image_format", "png")).lower() in ("jpg", "jpeg") else "png"
    rng = np.random.default_rng(int(scene.render.get("seed", 0)))
    render = dict(scene.render)
    quality = int(render.get("jpeg_quality") or 90)
    if ext == "jpg":
        render["jpeg_quality"] = 0  # the file's own encoding is the one compression
    files = safe_file_names([name for name, _ in scene.poses], "")
    with atomic_dir(out_dir, overwrite, command="simulate") as tmp:
        views = []
        for i, ((name, T), fname) in enumerate(zip(scene.poses, files)):
            image, mask = render_view(scene.solid, scene.camera, T, render, rng)
            img_path = tmp / "images" / f"{fname}.{ext}"
            sil_path = tmp / "silhouettes" / f"{fname}.png"
            write_image(img_path, image, quality)
            write_mask(sil_path, mask)
            views.append(View(name, scene.camera, T, out_dir / "images" / img_path.name, out_dir / "silhouettes" / sil_path.name))
            if progress:
                progress(i + 1, len(scene.poses), name)
        write_views(tmp / "views.json", ViewSet(views, scene.units), path_folder=out_dir)
        write_json(tmp / "truth.json", truth_dict(scene.solid, scene.units))
        scene_doc = dict(scene.doc)
        scene_doc["render"] = scene.render
        scene_doc.setdefault("format", format_string("scene"))
        write_json(tmp / "scene.json", scene_doc)
    return out_dir / "views.json"


def run_simulate(scene_path, out_dir, overwrite=False, progress=None):
    """File-level entry: read SCENE.json, write the capture folder."""
    scene = read_scene(scene_path)
    check_output(out_dir, overwrite, folder=True, inputs=[scene_path] + scene_files(scene.doc, scene_path),
                 command="simulate")
    return simulate_capture(scene, out_dir, overwrite, progress)


# --- scene helpers for tests, benchmarks and users' scripts -------------------------

def orbit_views(azimuths_deg, elevations_deg, distance, focus=(0, 0, 0), rolls_deg=None):
    """View entries for a scene dict (look-at poses)."""
    rolls_deg = rolls_deg or [0.0] * len(azimuths_deg)
    return [{"name": f"view_{i:02d}", "azimuth_deg": float(a), "elevation_deg": float(e), "distance": float(distance),
             "focus": [float(f) for f in focus], "roll_deg": float(r)}
            for i, (a, e, r) in enumerate(zip(azimuths_deg, elevations_deg, rolls_deg))]




def orthogonal_views(distance, focus=(0, 0, 0), azimuth0_deg=0.0):
    """Three mutually orthogonal viewing directions, all from above (elevation 35.26 deg)."""
    return orbit_views([azimuth0_deg, azimuth0_deg + 120, azimuth0_deg + 240], [ORTHO_ELEVATION_DEG] * 3, distance, focus)


def axis_views(distance, focus=(0, 0, 0)):
    """Three views along the world axes (+x, +y, +z), the thesis's simulated setup."""
    return orbit_views([0, 90, 0], [0, 0, 90], distance, focus)
