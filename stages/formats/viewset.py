"""views.json: the capture a pipeline run works on (``shapesil.views/1``).

A ViewSet is the parsed, checked file: per view a name, a Camera, the
``world_from_camera`` pose and the (resolved) image and silhouette paths, plus the
other keys the format has (capture's robot records) and a file's own ``x-`` keys,
which are kept and written back unchanged. Any other key is an error naming it and
the closest known one (a misspelt ``silhoutte`` must not silently mean "segment this"). An optional top-level
``truth`` names the capture's truth.json (relative to the file, like every path);
it is resolved on reading and written relative to wherever the views are written,
so every stage that writes a views.json carries it on.
``support_plane`` (top
level, optional) is the plane the object stands on, ``[nx, ny, nz, d]`` in the
world frame (``stages.geometry.plane``), kept with a unit normal.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stages.errors import ShapesilError
from stages.formats.fileformats import format_string, read_image, read_json, read_mask, rel, resolve, write_json
from stages.geometry.camera_model import Camera
from stages.geometry.plane import parse_plane, plane_to_list
from stages.geometry.poses import check_rigid


@dataclass
class View:
    name: str
    camera: Camera
    world_from_camera: np.ndarray
    image: Path | None = None
    silhouette: Path | None = None
    extra: dict = field(default_factory=dict)

    @property
    def camera_from_world(self):
        from stages.geometry.poses import invert

        return invert(self.world_from_camera)

    def load_silhouette(self):
        """(H, W) bool mask; checks it exists and matches the camera size."""
        if self.silhouette is None:
            raise ShapesilError(f"view {self.name!r}: has no silhouette (run `shapesil segment` first)")
        mask = read_mask(self.silhouette, f"view {self.name!r} silhouette")
        self._check_size(mask.shape, self.silhouette)
        return mask

    def load_image(self):
        if self.image is None:
            raise ShapesilError(f"view {self.name!r}: has no image")
        img = read_image(self.image, f"view {self.name!r} image")
        self._check_size(img.shape, self.image)
        return img

    def _check_size(self, shape, path):
        h, w = shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise ShapesilError(
                f"{path}: image is {w}x{h} but the camera of view {self.name!r} is "
                f"{self.camera.width}x{self.camera.height}"
            )


@dataclass
class ViewSet:
    views: list
    units: str = "m"
    path: Path | None = None
    extra: dict = field(default_factory=dict)
    truth: Path | None = None   # the capture's truth.json (resolved), when the file names one
    support_plane: np.ndarray | None = None   # (4,) [nx, ny, nz, d], unit normal, object on the +n side

    def calibration_files(self):
        """(camera.json, handeye.json) paths the capture recorded (``capture.calibration``), each None when
        absent. The paths are relative to the capture's views.json; a segmented copy elsewhere finds them
        through its ``segment.source``."""
        rec = (self.extra.get("capture") or {}).get("calibration") or {}
        bases = [self.path] if self.path is not None else []
        source = (self.extra.get("segment") or {}).get("source")
        if self.path is not None and isinstance(source, str):
            bases.append(resolve(self.path, source))
        out = []
        for key in ("camera", "handeye"):
            found = None
            if isinstance(rec.get(key), str):
                for base in bases:
                    p = resolve(base, rec[key])
                    if p.is_file():
                        found = p
                        break
            out.append(found)
        return tuple(out)

    def __len__(self):
        return len(self.views)

    def files(self):
        """Every file this view set reads: views.json, the images and the silhouettes."""
        out = [self.path] if self.path is not None else []
        for v in self.views:
            out += [p for p in (v.image, v.silhouette) if p is not None]
        return out


def truth_of(viewset):
    """The truth.json of a capture: the one its views.json names, else a truth.json
    beside it, else None. A named truth is returned even when it is missing (the
    reader then says so)."""
    if viewset.truth is not None:
        return Path(viewset.truth)
    if viewset.path is not None:
        beside = Path(viewset.path).parent / "truth.json"
        if beside.is_file():
            return beside
    return None


def truth_reference(views_path):
    """``truth_of`` for a views.json path without checking the whole file (for
    discovery over many captures): None also when the file cannot be read."""
    import json

    views_path = Path(views_path)
    try:
        doc = json.loads(views_path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        doc = None
    ref = doc.get("truth") if isinstance(doc, dict) else None
    return truth_of(ViewSet([], path=views_path, truth=resolve(views_path, ref) if isinstance(ref, str) and ref else None))


# The keys shapesil.views/1 has (a new key comes with a new version). Beyond them a file may carry
# its own data under keys starting with "x-", which are kept and passed on like the rest.
TOP_KEYS = ("format", "units", "views", "truth", "support_plane", "segment", "capture")
VIEW_KEYS = ("name", "image", "silhouette", "camera", "world_from_camera",
             # written by capture: the robot's pose and record, the plan, times, the image's details
             "base_from_flange", "pose_source", "robot", "planned", "timestamps", "image_info")
CAMERA_KEYS = ("width", "height", "K", "dist")


def check_keys(mapping, known, what):
    """ShapesilError naming the first key of ``mapping`` not in ``known`` (and the closest known one)."""
    import difflib

    for key in mapping:
        if key in known or (isinstance(key, str) and key.startswith("x-")):
            continue
        close = difflib.get_close_matches(str(key), known, n=1, cutoff=0.6)
        hint = f"; did you mean {close[0]!r}?" if close else f" (known: {', '.join(known)})"
        raise ShapesilError(f"{what}: unknown key {key!r}{hint} (a key of your own must start with 'x-')")


def read_views(path):
    """Read and check a views.json; errors name the file and the view.

    Parameters
    ----------
    path : str or Path
        A ``views.json`` (``shapesil.views/1``) or the folder holding one.

    Returns
    -------
    ViewSet
        ``.views``: one View per image (``name``, ``camera`` with ``K`` (3, 3) and
        ``dist`` (5,), ``world_from_camera`` (4, 4), ``image`` and ``silhouette`` paths);
        ``.units`` the length unit; ``.path`` the file read.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "views.json"
    doc = read_json(path, "views")
    check_keys(doc, TOP_KEYS, str(path))
    for i, v in enumerate(doc["views"]):
        check_keys(v, VIEW_KEYS, f"{path}: view {v.get('name', i)!r}")
        if isinstance(v.get("camera"), dict):
            check_keys(v["camera"], CAMERA_KEYS, f"{path}: view {v.get('name', i)!r} camera")
    views = []
    seen = set()
    for i, v in enumerate(doc["views"]):
        name = v["name"]
        what = f"{path}: view {name!r}"
        if name in seen:
            raise ShapesilError(f"{path}: two views are named {name!r}")
        seen.add(name)
        cam = Camera.from_dict(v["camera"], f"{what} camera")
        pose = check_rigid(v["world_from_camera"], f"{what} world_from_camera")
        extra = {k: copy.deepcopy(val) for k, val in v.items()
                 if k not in ("name", "camera", "world_from_camera", "image", "silhouette")}
        views.append(View(
            name, cam, pose,
            resolve(path, v["image"]) if v.get("image") else None,
            resolve(path, v["silhouette"]) if v.get("silhouette") else None,
            extra,
        ))
    extra = {k: copy.deepcopy(v) for k, v in doc.items()
             if k not in ("format", "units", "views", "truth", "support_plane")}
    truth = resolve(path, doc["truth"]) if doc.get("truth") else None
    plane = None
    if doc.get("support_plane") is not None:
        plane = parse_plane(doc["support_plane"], f"{path}: support_plane")
    return ViewSet(views, doc.get("units", "m"), path, extra, truth=truth, support_plane=plane)


def views_to_dict(viewset, folder):
    """The JSON document for ``viewset`` with paths relative to ``folder``."""
    out = []
    for v in viewset.views:
        d = {"name": v.name}
        if v.image is not None:
            d["image"] = rel(v.image, folder)
        if v.silhouette is not None:
            d["silhouette"] = rel(v.silhouette, folder)
        d["camera"] = v.camera.to_dict()
        d["world_from_camera"] = np.asarray(v.world_from_camera).tolist()
        d.update(v.extra)
        out.append(d)
    doc = {"format": format_string("views"), "units": viewset.units}
    if viewset.truth is not None:
        doc["truth"] = rel(viewset.truth, folder)
    if viewset.support_plane is not None:
        doc["support_plane"] = plane_to_list(viewset.support_plane)
    doc.update(viewset.extra)
    doc["views"] = out
    return doc


def write_views(path, viewset, path_folder=None):
    """Write a views.json atomically.

    Parameters
    ----------
    path : str or Path
        The file to write (its folder is created).
    viewset : ViewSet
        The views, as ``read_views`` returns them.
    path_folder : str or Path, optional
        Image and silhouette paths are written relative to this folder (default:
        the file's own; pass the final folder when writing into a temporary one
        that will be renamed).

    Returns
    -------
    None
    """
    path = Path(path)
    folder = Path(path_folder) if path_folder is not None else path.parent
    write_json(path, views_to_dict(viewset, folder))
