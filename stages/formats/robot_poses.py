"""Reading robot poses (``base_from_flange``) from the files robots and people write.

Three kinds of file, told apart by their content (not their name):

- **matrix text**: one row-major 4x4 per line, 16 numbers separated by spaces,
  tabs, commas or semicolons (12 numbers, the top three rows, are accepted too).
  Lengths in metres unless told otherwise, as in the shared ``RobotPosesVec.txt``.
- **E6POS text**: one KUKA ``{E6POS: X 284.99, Y -694.39, Z 41.25, A 131.43, B -0.02,
  C 179.99, ...}`` per line (anything before the first ``{`` is ignored, so
  ``DECL E6POS XP1={...}`` lines work). Always millimetres and degrees, with
  ``R = Rz(A) @ Ry(B) @ Rx(C)`` (``stages.geometry.poses.e6pos_to_matrix``).
- **views.json** (``shapesil.views/1``, what ``capture`` records): per view a
  ``base_from_flange`` 4x4 in the file's ``units`` (default metres) or, failing
  that, the raw ``e6pos`` string; a view's ``image`` is kept so images can pair
  with their poses without being listed again.

Blank lines and comments (``#``, ``%``, ``//``) are skipped in text files. Every
pose is checked to be rigid and re-orthonormalized, and errors name the file
and the line or view.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stages.errors import ShapesilError
from stages.formats.fileformats import check_format, load_json, normalise_units, read_text, resolve, validate, write_bytes
from stages.geometry.poses import check_rigid, e6pos_to_matrix, format_e6pos, matrix_to_e6pos, parse_e6pos

log = logging.getLogger("shapesil")

# metres per unit
UNITS = {"m": 1.0, "mm": 1e-3}

_COMMENT = re.compile(r"(#|%|//).*$")
_SPLIT = re.compile(r"[\s,;]+")


def unit_factor(src, dst):
    """Factor that turns a length in unit ``src`` into unit ``dst`` (``"m"`` or ``"mm"``)."""
    src, dst = (normalise_units(u, "poses") if isinstance(u, str) and u not in UNITS else u for u in (src, dst))
    for u in (src, dst):
        if u not in UNITS:
            raise ShapesilError(f"unknown length unit {u!r} (use one of {', '.join(UNITS)})")
    return UNITS[src] / UNITS[dst]


def scale_translation(T, factor):
    """Copy of (..., 4, 4) transforms with the translation multiplied by ``factor``."""
    T = np.array(T, dtype=float, copy=True)
    T[..., :3, 3] *= factor
    return T


def orthonormalize(T):
    """Copy of a (4, 4) transform whose rotation is projected onto SO(3) (SVD)."""
    T = np.array(T, dtype=float, copy=True)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    T[:3, :3] = R
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


@dataclass
class RobotPoses:
    """Poses read from one file.

    base_from_flange : (N, 4, 4) float64, translation in ``units``
    labels : where each pose came from (``"line 3"``, ``"view 'v02'"``), for messages
    images : per pose the image recorded beside it (views.json) or None
    kind : ``"matrix"``, ``"e6pos"`` or ``"views"``
    """

    base_from_flange: np.ndarray
    units: str
    source: Path
    kind: str
    labels: list = field(default_factory=list)
    images: list = field(default_factory=list)

    def __len__(self):
        return len(self.base_from_flange)

    def in_units(self, units):
        """base_from_flange (N, 4, 4) converted to ``units``."""
        return scale_translation(self.base_from_flange, unit_factor(self.units, units))


def _text_lines(path):
    text = read_text(path, "a poses file")
    out = []
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if "{" in line:  # E6POS: keep the braces, drop "DECL E6POS XP1=" before them
            line = line[line.index("{"):]
        else:
            line = _COMMENT.sub("", line).strip()
        if line:
            out.append((n, line))
    return text, out


def _parse_matrix_line(path, n, line):
    parts = [p for p in _SPLIT.split(line) if p]
    try:
        values = np.array([float(p) for p in parts])
    except ValueError:
        raise ShapesilError(f"{path}: line {n}: expected 16 numbers (a row-major 4x4) or an E6POS, got {line[:60]!r}") from None
    if values.size == 12:
        values = np.append(values, [0.0, 0.0, 0.0, 1.0])
    if values.size != 16:
        raise ShapesilError(f"{path}: line {n}: expected 16 numbers (a row-major 4x4), got {values.size}")
    return values.reshape(4, 4)


_E6POS_HINT = re.compile(r"(^|[\s,{:])[XYZABC]\s+[-+]?[.\d]", re.IGNORECASE)


def _looks_like_e6pos(line):
    return "{" in line or _E6POS_HINT.search(line) is not None


def _check_pose(T, what):
    T = check_rigid(T, what, tol=1e-4)
    return orthonormalize(T)


def read_poses(path, units=None):
    """Read base_from_flange poses from a matrix text, E6POS text or views.json file.

    ``units`` is the length unit of a matrix text file (default ``"m"``); E6POS is
    always mm and a views.json says its own ``units``, so for those a different
    ``units`` is an error. Returns a :class:`RobotPoses`; raises ShapesilError
    naming the file and the line or view for anything malformed.
    """
    path = Path(path)
    if units is not None and units not in UNITS:
        raise ShapesilError(f"unknown length unit {units!r} (use one of {', '.join(UNITS)})")
    if not path.exists():
        raise ShapesilError(f"{path}: no such file")
    text, lines = _text_lines(path)
    if re.match(r'\s*\{\s*"', text):  # a JSON object (an E6POS line starts "{E6POS" or "{X")
        return _read_views_poses(path, units)
    if not lines:
        raise ShapesilError(f"{path}: no poses in the file (expected one 4x4 or E6POS per line)")
    kinds = {_looks_like_e6pos(line) for _, line in lines}
    if len(kinds) > 1:
        raise ShapesilError(f"{path}: mixes E6POS lines and matrix lines; use one kind per file")
    mats, labels = [], []
    if kinds == {True}:
        if units not in (None, "mm"):
            raise ShapesilError(f"{path}: E6POS poses are always in mm; --pose-units {units} does not apply")
        for n, line in lines:
            try:
                fields = parse_e6pos(line)
            except ShapesilError as exc:
                raise ShapesilError(f"{path}: line {n}: {exc}") from None
            mats.append(_check_pose(e6pos_to_matrix(fields), f"{path}: line {n}"))
            labels.append(f"line {n}")
        return RobotPoses(np.array(mats), "mm", path, "e6pos", labels, [None] * len(mats))
    units = units or "m"
    for n, line in lines:
        mats.append(_check_pose(_parse_matrix_line(path, n, line), f"{path}: line {n}"))
        labels.append(f"line {n}")
    mats = np.array(mats)
    _warn_units(path, mats, units)
    return RobotPoses(mats, units, path, "matrix", labels, [None] * len(mats))


def _warn_units(path, mats, units):
    reach = float(np.abs(mats[:, :3, 3]).max(initial=0.0))
    if units == "m" and reach > 20:
        log.warning("warning: %s: translations up to %.4g read as metres; if they are millimetres, "
                    "pass --pose-units mm", path, reach)
    if units == "mm" and 0 < reach < 5:
        log.warning("warning: %s: translations only up to %.4g read as millimetres; if they are metres, "
                    "pass --pose-units m", path, reach)


def _read_views_poses(path, units):
    doc = load_json(path)
    check_format(doc, "views", path)
    validate(doc, "views", path)
    file_units = normalise_units(doc.get("units", "m"), f"{path}: units")
    if file_units not in UNITS:
        raise ShapesilError(f"{path}: units {file_units!r} not supported (use one of {', '.join(UNITS)})")
    if units is not None and units != file_units:
        raise ShapesilError(f"{path}: the file says its poses are in {file_units!r}; --pose-units {units} does not apply")
    mats, labels, images = [], [], []
    for i, v in enumerate(doc["views"]):
        name = v.get("name", f"#{i}")
        what = f"{path}: view {name!r}"
        if "base_from_flange" in v:
            T = _check_pose(v["base_from_flange"], f"{what} base_from_flange")
        elif "e6pos" in v:
            try:
                fields = parse_e6pos(v["e6pos"])
            except ShapesilError as exc:
                raise ShapesilError(f"{what}: {exc}") from None
            T = _check_pose(e6pos_to_matrix(fields, unit_factor("mm", file_units)), f"{what} e6pos")
        else:
            raise ShapesilError(f"{what}: has neither base_from_flange nor e6pos (a robot pose is needed)")
        mats.append(T)
        labels.append(f"view {name!r}")
        images.append(resolve(path, v["image"]) if v.get("image") else None)
    if not mats:
        raise ShapesilError(f"{path}: has no views")
    return RobotPoses(np.array(mats), file_units, path, "views", labels, images)


# --- writers (used by the synthetic tests and by people converting files) --------

def format_matrix_line(T, digits=9):
    """One row-major 4x4 as a tab-separated line (the shared RobotPosesVec.txt layout)."""
    return "\t".join(f"{v:.{digits}f}" for v in np.asarray(T, dtype=float).ravel())


def write_matrix_poses(path, base_from_flange, digits=9):
    """Write (N, 4, 4) poses, one row-major 4x4 per line, atomically."""
    lines = [format_matrix_line(T, digits) for T in np.asarray(base_from_flange, dtype=float)]
    write_bytes(path, ("\n".join(lines) + "\n").encode())


def write_e6pos_poses(path, base_from_flange, units="m", digits=3):
    """Write (N, 4, 4) poses given in ``units`` as KUKA E6POS lines (mm, deg), atomically."""
    f = unit_factor(units, "mm")
    lines = [format_e6pos(matrix_to_e6pos(scale_translation(T, f)), digits) for T in np.asarray(base_from_flange)]
    write_bytes(path, ("\n".join(lines) + "\n").encode())
