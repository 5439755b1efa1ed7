"""Camera calibration: intrinsics from board images, and the eye-in-hand transform.

Two stages, each pure functions plus one ``run_*`` that does the file I/O:

- :func:`run_calibrate_intrinsics` detects a chessboard (``findChessboardCornersSB``)
  or a ChArUco board in every image, calibrates ``K`` and ``dist``
  (``[k1, k2, p1, p2, k3]``) with ``cv2.calibrateCameraExtended`` and writes
  ``shapesil.camera/1``.
- :func:`run_calibrate_handeye` pairs board images with robot poses
  (``base_from_flange``), solves ``flange_from_camera`` with OpenCV's closed-form
  methods, picks the most consistent one, refines it by minimising the
  reprojection error of every board corner through the robot's kinematic chain,
  and writes ``shapesil.handeye/1`` with the residuals a user needs to trust it.

The readers of the files it writes are in :mod:`stages.formats.calibration_files`.

Frames: ``camera_from_target`` is a board pose seen by the camera (OpenCV's
``rvec, tvec``); a sample of the board in the robot base is
``base_from_target = base_from_flange @ flange_from_camera @ camera_from_target``.
Board frame: origin at the first inner corner, x along the ``cols`` corners of a
row, y along the rows, z = x cross y pointing away from the camera that sees its
front (a ChArUco board uses OpenCV's frame, origin at the board's outer corner).
"""

from __future__ import annotations

import logging
import math
import re
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages import __version__
from stages.errors import ShapesilError
from stages.formats.calibration_files import read_camera
from stages.formats.fileformats import (
    check_output,
    clean_float,
    format_string,
    read_image,
    rel,
    write_json,
)
from stages.formats.robot_poses import UNITS, read_poses, scale_translation, unit_factor
from stages.geometry.camera_model import Camera
from stages.geometry.poses import check_rigid, invert, make_transform
from stages.geometry.rotations import matrix_from_rotvec, rotvec_from_matrix
from stages.stage_options import option

log = logging.getLogger("shapesil")

DIST_MODELS = ("full", "no-k3", "radial", "none")
HANDEYE_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")
REFINE_MODES = ("auto", "none", "pose", "camera")
MIN_CHARUCO_CORNERS = 6
# Camera refinement in `--refine auto` is kept only if it at least halves the
# reprojection error of the kinematic chain (see refine_handeye / docs).
CAMERA_REFINE_GAIN = 0.5
CAMERA_REFINE_MAX_FOCAL_CHANGE = 0.05


# --- boards ------------------------------------------------------------------

_LENGTH_RE = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(mm|cm|m)\s*$")
_BOARD_RE = re.compile(r"^\s*(\d+)\s*[xX×]\s*(\d+)\s*$")


def _prefix(what):
    return f"{what}: " if what else ""


def parse_length(text, what=None):
    """'20mm', '2 cm', '0.02m' -> metres. A unit is required (boards are printed in mm, robots use m)."""
    m = _LENGTH_RE.match(str(text))
    if not m:
        raise ShapesilError(f"{_prefix(what)}{text!r} is not a length with a unit, e.g. 20mm or 0.02m")
    value = float(m.group(1)) * {"mm": 1e-3, "cm": 1e-2, "m": 1.0}[m.group(2)]
    if not value > 0:
        raise ShapesilError(f"{_prefix(what)}{text!r} must be positive")
    return value


def parse_board_size(text, what=None):
    """'9x6' -> (9, 6): inner corners per row, rows of inner corners."""
    m = _BOARD_RE.match(str(text))
    if not m:
        raise ShapesilError(f"{_prefix(what)}{text!r} is not COLSxROWS of inner corners, e.g. 9x6")
    cols, rows = int(m.group(1)), int(m.group(2))
    if cols < 2 or rows < 2:
        raise ShapesilError(f"{_prefix(what)}{text!r} needs at least 2x2 inner corners")
    return cols, rows


def aruco_dictionaries():
    import cv2

    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int))


@dataclass(frozen=True)
class Board:
    """A calibration target.

    cols, rows : inner corners per row and number of rows of inner corners (a
        ChArUco board of cols x rows inner corners has (cols+1) x (rows+1) squares)
    square : side of a square in metres
    kind : "chessboard" or "charuco"; marker (metres), dictionary and legacy
        (OpenCV's pre-4.6 ChArUco layout) only for ChArUco
    """

    cols: int
    rows: int
    square: float
    kind: str = "chessboard"
    marker: float | None = None
    dictionary: str = "DICT_6X6_250"
    legacy: bool = False

    def __post_init__(self):
        if self.kind not in ("chessboard", "charuco"):
            raise ShapesilError(f"board: unknown kind {self.kind!r} (chessboard or charuco)")
        if self.cols < 2 or self.rows < 2:
            raise ShapesilError(f"board: needs at least 2x2 inner corners, got {self.cols}x{self.rows}")
        if not self.square > 0:
            raise ShapesilError("board: the square size must be positive")
        if self.kind == "charuco":
            if self.marker is None or not 0 < self.marker < self.square:
                raise ShapesilError("board: a ChArUco marker must be smaller than a square (give --marker)")
            if self.dictionary not in aruco_dictionaries():
                raise ShapesilError(f"board: unknown ArUco dictionary {self.dictionary!r}")

    @property
    def n_corners(self):
        return self.cols * self.rows

    @property
    def symmetric(self):
        """A chessboard whose 180-degree turn looks the same (cols + rows even): its origin is ambiguous."""
        return self.kind == "chessboard" and (self.cols + self.rows) % 2 == 0

    def describe(self):
        text = f"{self.cols}x{self.rows} {'ChArUco' if self.kind == 'charuco' else 'chessboard'}, {self.square * 1000:g} mm squares"
        if self.kind == "charuco":
            text += f", {self.marker * 1000:g} mm {self.dictionary} markers"
        return text

    def object_points(self, units="m"):
        """(cols * rows, 3) float64 corner positions in the board frame, indexed by corner id."""
        if self.kind == "charuco":
            pts = np.asarray(self.cv_board().getChessboardCorners(), dtype=float).reshape(-1, 3)
        else:
            j, i = np.mgrid[0:self.rows, 0:self.cols]
            pts = np.column_stack([i.ravel() * self.square, j.ravel() * self.square, np.zeros(self.n_corners)])
        return pts * unit_factor("m", units)

    def cv_board(self):
        """The cv2.aruco.CharucoBoard (lengths in metres)."""
        import cv2

        if self.kind != "charuco":
            raise ShapesilError("board: not a ChArUco board")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard((self.cols + 1, self.rows + 1), self.square, self.marker, dictionary)
        if self.legacy:
            board.setLegacyPattern(True)
        return board

    def to_dict(self):
        d = {"type": self.kind, "cols": self.cols, "rows": self.rows, "square_m": clean_float(self.square)}
        if self.kind == "charuco":
            d.update(marker_m=clean_float(self.marker), dictionary=self.dictionary, legacy_pattern=self.legacy)
        return d

    @classmethod
    def from_dict(cls, d, what="board"):
        try:
            return cls(int(d["cols"]), int(d["rows"]), float(d["square_m"]), d.get("type", "chessboard"),
                       d.get("marker_m"), d.get("dictionary", "DICT_6X6_250"), bool(d.get("legacy_pattern", False)))
        except (KeyError, TypeError, ValueError) as exc:
            raise ShapesilError(f"{what}: malformed board description ({exc})") from None


# --- options -----------------------------------------------------------------

@dataclass(frozen=True)
class BoardOptions:
    """The calibration board, as both calibrate commands take it (``[board]`` in a config file).

    Kept as the text a user writes (``9x6``, ``20mm``) so a config file reads like
    the command line; :meth:`board` parses it and :meth:`check_given` reports a
    bad value or combination as a usage error.
    """

    SECTION = "board"
    board_size: str | None = option(None, "Inner corners per row x rows of inner corners, e.g. 9x6 (also for "
                                    "ChArUco); calibrate handeye's default: the board recorded in --camera.",
                                    flag="--board", kind="str", metavar="COLSxROWS")
    square: str | None = option(None, "Side of one square, with a unit: 20mm, 2cm, 0.02m (calibrate handeye's "
                                "default: from --camera).", kind="str", metavar="LENGTH")
    charuco: bool = option(False, "The board is a ChArUco board (needs --marker).")
    marker: str | None = option(None, "ChArUco marker side, with a unit, e.g. 15mm.", kind="str", metavar="LENGTH")
    dictionary: str = option("DICT_6X6_250", "ChArUco ArUco dictionary (an OpenCV DICT_* name).")
    legacy_charuco: bool = option(False, "ChArUco board in OpenCV's pre-4.6 layout (boards with an even number "
                                  "of rows).")

    def check_given(self, given):
        """(field, message) for a bad value or combination (the command line's usage errors)."""
        try:
            self.board()
        except _BoardOptionError as exc:
            if not exc.missing:  # a half-given board is the run's to refuse (intrinsics: a missing option)
                return [(exc.field, str(exc))]
        return []

    def board(self):
        """The Board these options describe, or None when neither --board nor --square is set."""
        size = square = marker = None
        try:
            size = None if self.board_size is None else parse_board_size(self.board_size)
        except ShapesilError as exc:
            raise _BoardOptionError("board_size", str(exc)) from None
        for name in ("square", "marker"):
            text = getattr(self, name)
            try:
                value = None if text is None else parse_length(text)
            except ShapesilError as exc:
                raise _BoardOptionError(name, str(exc)) from None
            square, marker = (value, marker) if name == "square" else (square, value)
        if size is None and square is None:
            if self.charuco or marker is not None:
                raise _BoardOptionError("board_size", "--charuco and --marker need --board and --square")
            return None
        if size is None or square is None:
            missing = ("board_size", "--board") if size is None else ("square", "--square")
            raise _BoardOptionError(missing[0], f"give both --board and --square ({missing[1]} is missing)",
                                    missing=True)
        if marker is not None and not self.charuco:
            raise _BoardOptionError("marker", "--marker is only for ChArUco boards (add --charuco)")
        if self.charuco:
            if marker is None:
                raise _BoardOptionError("marker", "a ChArUco board needs --marker (the marker side, e.g. 15mm)")
            if marker >= square:
                raise _BoardOptionError("marker", "the marker must be smaller than the square")
            if self.dictionary not in aruco_dictionaries():
                raise _BoardOptionError("dictionary", f"unknown dictionary {self.dictionary!r}; e.g. DICT_4X4_50, "
                                        "DICT_5X5_100, DICT_6X6_250")
        try:
            return Board(size[0], size[1], square, "charuco" if self.charuco else "chessboard",
                         marker if self.charuco else None, self.dictionary, self.legacy_charuco)
        except ShapesilError as exc:
            raise _BoardOptionError("board_size", str(exc)) from None


class _BoardOptionError(ShapesilError):
    """A bad board option: ``field`` names it; ``missing``: one of --board / --square is not given."""

    def __init__(self, field, message, missing=False):
        super().__init__(message)
        self.field = field
        self.missing = missing


@dataclass(frozen=True)
class IntrinsicsOptions:
    """``calibrate intrinsics``: how K and the distortion are fitted (``[intrinsics]``)."""

    SECTION = "intrinsics"
    dist_model: str = option("full", "Distortion to fit: full = k1 k2 p1 p2 k3; no-k3; radial = k1 k2; none.",
                             choices=DIST_MODELS)
    min_images: int = option(5, "Fewest usable images to calibrate from.", min=3, max=1_000_000)
    max_view_error: float | None = option(None, "Reject images whose reprojection error is above this (px). "
                                          "Default: 3x the median, at least 1 px.", kind="float", min=1e-6, max=1e6)


@dataclass(frozen=True)
class HandeyeOptions:
    """``calibrate handeye``: the solver and the output's units (``[handeye]``)."""

    SECTION = "handeye"
    method: str = option("auto", "OpenCV hand-eye method; auto = the one whose board poses in the base agree best.",
                         choices=("auto",) + HANDEYE_METHODS)
    refine: str = option("auto", "Reprojection refinement: none, pose (hand-eye and board), camera (also fx fy cx "
                         "cy), auto (pose; camera only if it halves the error).", choices=REFINE_MODES)
    pose_units: str | None = option(None, "Length unit of a 4x4-per-line poses file (default m; E6POS is always "
                                    "mm).", kind="str", choices=tuple(UNITS))
    units: str | None = option(None, "Length unit of the output (default: the poses' unit).", kind="str",
                               choices=tuple(UNITS))
    record_plane: bool = option(False, "The board lay on the table the objects will stand on: record its plane as "
                                "support_plane (and print it, for capture --support-plane).", flag="--board-plane")
    board_thickness: float = option(0.0, "With --board-plane: the board's thickness in the output's unit (the table "
                                    "lies that much lower once the board is taken away).", min=0, max=1e6)


# --- detection ---------------------------------------------------------------

@dataclass
class Detection:
    """The board found (or not) in one image.

    ids : (M,) int corner ids (index into Board.object_points); corners : (M, 2) float64 pixels
    """

    path: Path
    width: int
    height: int
    ids: np.ndarray | None = None
    corners: np.ndarray | None = None
    reason: str | None = None
    how: str = ""

    @property
    def found(self):
        return self.corners is not None


def _sb(gray, size):
    import cv2

    ok, corners = cv2.findChessboardCornersSB(gray, size, flags=0)
    if not ok or corners is None:
        return None
    return np.asarray(corners, dtype=np.float64).reshape(-1, 2)


def _match_order(fine, coarse, tol):
    """Reorder ``fine`` (M, 2) to the corner order of ``coarse`` (M, 2), or None if they disagree."""
    d2 = ((coarse[:, None, :] - fine[None, :, :]) ** 2).sum(-1)
    idx = d2.argmin(axis=1)
    if len(set(idx.tolist())) != len(idx) or np.sqrt(d2[np.arange(len(idx)), idx]).max() > tol:
        return None
    return fine[idx]


def detect_chessboard(gray, cols, rows, coarse_side=1100):
    """Inner corners (cols * rows, 2) float64 of a chessboard in a grey image, or None.

    Large images are searched at a reduced size first (``coarse_side`` pixels on
    the long side), then the corners are found again at full resolution in a
    crop around the coarse board, which is several times faster than a
    full-resolution search and as accurate. Falls back to a full-resolution
    search, then to the coarse corners, if a step fails. Returns
    ``(corners, how)``.
    """
    import cv2

    size = (cols, rows)
    h, w = gray.shape[:2]
    scale = int(math.ceil(max(h, w) / coarse_side)) if max(h, w) > 1.25 * coarse_side else 1
    coarse = None
    if scale > 1:
        hh, ww = (h // scale) * scale, (w // scale) * scale
        small = cv2.resize(gray[:hh, :ww], (ww // scale, hh // scale), interpolation=cv2.INTER_AREA)
        c = _sb(small, size)
        if c is not None:
            coarse = c * scale + (scale - 1) / 2.0  # small pixel centre -> full-resolution pixel
            grid = coarse.reshape(rows, cols, 2)
            pitch = float(np.median(np.linalg.norm(np.diff(grid, axis=1), axis=2)))
            margin = int(math.ceil(1.5 * pitch + 8))
            x0, y0 = np.maximum(np.floor(coarse.min(0)).astype(int) - margin, 0)
            x1, y1 = np.minimum(np.ceil(coarse.max(0)).astype(int) + margin + 1, [w, h])
            fine = _sb(np.ascontiguousarray(gray[y0:y1, x0:x1]), size)
            if fine is not None:
                fine = _match_order(fine + [x0, y0], coarse, 0.4 * pitch)
                if fine is not None:
                    return fine, "coarse-to-fine"
    full = _sb(gray, size)
    if full is not None:
        return full, "full resolution"
    if coarse is not None:
        return coarse, "coarse only"
    return None, ""


def detect_charuco(gray, board):
    """(ids (M,), corners (M, 2)) of the ChArUco corners found, or (None, None)."""
    import cv2

    detector = cv2.aruco.CharucoDetector(board.cv_board())
    corners, ids, _, _ = detector.detectBoard(gray)
    if ids is None or corners is None or len(ids) == 0:
        return None, None
    return np.asarray(ids, dtype=int).ravel(), np.asarray(corners, dtype=np.float64).reshape(-1, 2)


def detect_board(gray, board):
    """Detect ``board`` in a grey (H, W) uint8 image: (ids, corners, how, reason)."""
    if board.kind == "charuco":
        ids, corners = detect_charuco(gray, board)
        if ids is None:
            return None, None, "", "board not found"
        if len(ids) < MIN_CHARUCO_CORNERS:
            return None, None, "", f"only {len(ids)} ChArUco corners found (need {MIN_CHARUCO_CORNERS})"
        return ids, corners, "charuco", None
    corners, how = detect_chessboard(gray, board.cols, board.rows)
    if corners is None:
        return None, None, "", "board not found"
    return np.arange(board.n_corners), corners, how, None


def _detect_one(path, board):
    import cv2

    gray = read_image(path, flags=cv2.IMREAD_GRAYSCALE)
    h, w = gray.shape[:2]
    ids, corners, how, reason = detect_board(gray, board)
    return Detection(Path(path), w, h, ids, corners, reason, how)


_DETECTION_CACHE: dict = {}
_DETECTION_CACHE_SIZE = 512


def _cache_key(path, board):
    try:
        st = path.stat()
    except OSError:
        return None
    return (str(path.resolve()), st.st_mtime_ns, st.st_size, board)


def detect_images(paths, board, jobs=2, progress=None, cache=True):
    """Detect the board in every image, ``jobs`` images at a time (threads; OpenCV
    releases the GIL). Returns one :class:`Detection` per path, in order; an
    unreadable image raises ShapesilError naming it.

    With ``cache`` a detection is remembered for the life of the process, keyed
    by the file's path, modification time and size and by the board, so that
    calibrating intrinsics and then hand-eye from the same images in one
    process detects each board once.
    """
    import cv2

    paths = [Path(p) for p in paths]
    keys = [_cache_key(p, board) if cache else None for p in paths]
    todo = [i for i, k in enumerate(keys) if k is None or k not in _DETECTION_CACHE]
    jobs = max(1, min(int(jobs), len(todo) or 1))
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1 if jobs > 1 else threads)  # one OpenCV thread per worker: no oversubscription
    t0 = time.perf_counter()
    out = [None] * len(paths)
    try:
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            futures = {i: pool.submit(_detect_one, paths[i], board) for i in todo}
            for i in range(len(paths)):
                if i in futures:
                    out[i] = futures[i].result()
                    if keys[i] is not None:
                        if len(_DETECTION_CACHE) >= _DETECTION_CACHE_SIZE:
                            _DETECTION_CACHE.pop(next(iter(_DETECTION_CACHE)))
                        _DETECTION_CACHE[keys[i]] = out[i]
                else:
                    out[i] = _DETECTION_CACHE[keys[i]]
                    out[i] = Detection(paths[i], out[i].width, out[i].height, out[i].ids, out[i].corners,
                                       out[i].reason, out[i].how)
                if progress:
                    progress(i + 1, len(paths), paths[i].name)
    finally:
        cv2.setNumThreads(threads)
    found = sum(d.found for d in out)
    log.info("found the board in %d of %d images in %.1f s (%d detected, %d workers)", found, len(out),
             time.perf_counter() - t0, len(todo), jobs)
    return out


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm")


def expand_images(paths):
    """Image paths from files and folders (a folder gives its images sorted by name)."""
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES and q.is_file())
            if not found:
                raise ShapesilError(f"{p}: folder has no images ({', '.join(IMAGE_SUFFIXES)})")
            out.extend(found)
        else:
            out.append(p)
    return out


def check_same_size(detections):
    """All images must come from one camera: raise naming the first odd one."""
    if not detections:
        raise ShapesilError("no images given")
    first = detections[0]
    for d in detections[1:]:
        if (d.width, d.height) != (first.width, first.height):
            raise ShapesilError(f"{d.path}: image is {d.width}x{d.height} but {first.path} is "
                                f"{first.width}x{first.height}; calibrate one camera (one image size) at a time")
    return first.width, first.height


# --- intrinsics --------------------------------------------------------------

def _dist_flags(model):
    import cv2

    if model not in DIST_MODELS:
        raise ShapesilError(f"unknown distortion model {model!r} (use one of {', '.join(DIST_MODELS)})")
    return {
        "full": 0,
        "no-k3": cv2.CALIB_FIX_K3,
        "radial": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
        "none": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    }[model]


def calibrate_points(object_points, image_points, width, height, dist_model="full"):
    """Intrinsics from board observations.

    object_points : list of (M_i, 3) board-frame points; image_points : list of (M_i, 2) pixels
    Returns dict: K (3, 3), dist (5,), rms (px, over all corners), per_view (N,) px,
    std (fx, fy, cx, cy, k1, k2, p1, p2, k3 standard deviations), camera_from_target (N, 4, 4).
    """
    import cv2

    obj = [np.asarray(o, dtype=np.float32).reshape(-1, 1, 3) for o in object_points]
    img = [np.asarray(p, dtype=np.float32).reshape(-1, 1, 2) for p in image_points]
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    try:
        rms, K, dist, rvecs, tvecs, std_in, _, per_view = cv2.calibrateCameraExtended(
            obj, img, (int(width), int(height)), None, None, flags=_dist_flags(dist_model), criteria=criteria)
    except cv2.error as exc:
        raise ShapesilError(f"OpenCV could not calibrate from these views ({str(exc).strip().splitlines()[-1]})") from None
    dist = np.asarray(dist, dtype=float).ravel()[:5]
    dist = np.concatenate([dist, np.zeros(5 - dist.size)])
    poses = np.array([make_transform(_rodrigues(r), np.asarray(t, float).ravel()) for r, t in zip(rvecs, tvecs)])
    return {
        "K": np.asarray(K, dtype=float), "dist": dist, "rms": float(rms),
        "per_view": np.asarray(per_view, dtype=float).ravel(),
        "std": np.asarray(std_in, dtype=float).ravel()[:9], "camera_from_target": poses,
    }


def _rodrigues(rvec):
    return matrix_from_rotvec(np.asarray(rvec, dtype=float).reshape(3))


def calibrate_intrinsics(detections, board, dist_model="full", min_images=5, max_view_error=None):
    """Calibrate from detections (see :func:`detect_images`), rejecting views that do not fit.

    Outliers, one at a time: the view with the largest reprojection error is
    checked against a calibration from all the other views (so it cannot hide
    by bending the fit towards itself); it is rejected if its error there is
    above ``max_view_error`` px (default: 3 x the median error of the other
    views, and at least 1 px). Returns (result dict of :func:`calibrate_points`
    plus ``used`` indices, per-image list of {used, reason, rms_px, corners}).
    """
    width, height = check_same_size(detections)
    found = [i for i, d in enumerate(detections) if d.found]
    status = [{"used": False, "reason": d.reason or "board not found"} for d in detections]
    if not found:
        raise ShapesilError(f"the {board.describe()} was not found in any of the {len(detections)} images "
                            f"(first: {detections[0].path}); check --board (inner corners) and the images")
    if len(found) < min_images:
        raise ShapesilError(f"the board was found in only {len(found)} of {len(detections)} images; "
                            f"need at least {min_images} usable images")
    obj_all = board.object_points("m")

    def run(idx):
        return calibrate_points([obj_all[detections[i].ids] for i in idx],
                                [detections[i].corners for i in idx], width, height, dist_model)

    used = list(found)
    result = run(used)
    limit = None
    while len(used) > 3:
        worst = used[int(np.argmax(result["per_view"]))]
        others = [i for i in used if i != worst]
        res_o = run(others)
        cam_o = Camera(width, height, res_o["K"], res_o["dist"])
        err = float(board_poses(cam_o, [detections[worst]], board, "m")[1][0])
        limit = float(max_view_error) if max_view_error is not None else max(3.0 * float(np.median(res_o["per_view"])), 1.0)
        if err <= limit:
            break
        if len(others) < min_images:
            raise ShapesilError(f"{detections[worst].path}: does not fit the other images (reprojection error "
                                f"{err:.3g} px, limit {limit:.3g} px) and without it only {len(others)} usable "
                                f"images remain; need at least {min_images}")
        status[worst] = {"used": False, "reason": f"reprojection error {err:.3g} px (calibrated from the other "
                                                  f"images) is above {limit:.3g} px", "rms_px": clean_float(err, 6)}
        log.warning("warning: %s: rejected, reprojection error %.3g px is above %.3g px", detections[worst].path,
                    err, limit)
        used, result = others, res_o
    for i, e in zip(used, result["per_view"]):
        status[i] = {"used": True, "rms_px": clean_float(e, 6), "corners": int(len(detections[i].ids))}
    result["used"] = used
    result["view_error_limit"] = limit
    return result, status


def camera_document(result, status, detections, board, width, height, output, options):
    """The shapesil.camera/1 dict for a calibration result."""
    std = result["std"]
    names = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"]
    images = []
    for d, s in zip(detections, status):
        entry = {"path": rel(Path(d.path).resolve(), Path(output).resolve().parent)}
        entry.update(s)
        images.append(entry)
    return {
        "format": format_string("camera"),
        "width": int(width),
        "height": int(height),
        "K": [[clean_float(v) for v in row] for row in result["K"]],
        "dist": [clean_float(v) for v in result["dist"]],
        "rms": clean_float(result["rms"], 6),
        "std": {n: clean_float(v, 6) for n, v in zip(names, std)},
        "board": board.to_dict(),
        "images_used": len(result["used"]),
        "images": images,
        "options": options,
        "software": f"shapesil {__version__} calibrate intrinsics",
    }


def run_calibrate_intrinsics(images, output, board, dist_model="full", min_images=5, max_view_error=None,
                             jobs=2, overwrite=False, progress=None):
    """Detect ``board`` in ``images``, calibrate, write ``output`` (shapesil.camera/1).

    Returns the written document. Raises ShapesilError for unreadable images,
    images of different sizes, a board never found or too few usable images;
    nothing is written then.
    """
    output = Path(output)
    check_output(output, overwrite, inputs=list(images))
    images = [Path(p) for p in images]
    if not images:
        raise ShapesilError("no images given")
    detections = detect_images(images, board, jobs, progress)
    result, status = calibrate_intrinsics(detections, board, dist_model, min_images, max_view_error)
    width, height = detections[0].width, detections[0].height
    options = {"board": board.to_dict(), "dist_model": dist_model, "min_images": min_images,
               "max_view_error_px": max_view_error, "view_error_limit_px": None if result["view_error_limit"] is None else clean_float(result["view_error_limit"], 6)}
    doc = camera_document(result, status, detections, board, width, height, output, options)
    Camera.checked(width, height, result["K"], result["dist"], str(output))
    write_json(output, doc)
    return doc


# --- hand-eye ------------------------------------------------------------------

def _rotation_angles(R):
    """(N, 3, 3) -> (N,) rotation angles in radians."""
    tr = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    return np.arccos(tr)


def _rotation_axes(R):
    """(N, 3, 3) -> (N, 3) unit axes (arbitrary where the angle is ~0)."""
    v = rotvec_from_matrix(R)
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _invert_all(T):
    """(N, 4, 4) rigid transforms -> inverses."""
    R = T[:, :3, :3]
    out = np.zeros_like(T)
    out[:, :3, :3] = np.transpose(R, (0, 2, 1))
    out[:, :3, 3] = -np.einsum("nji,nj->ni", R, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def check_motion(base_from_flange, what, min_angle_deg=1.0, min_axis_deg=5.0):
    """Raise unless the poses can determine a hand-eye transform.

    Needs at least 3 poses, and flange rotations (between pairs of poses, in the
    flange frame) about at least two axes more than ``min_axis_deg`` apart; the
    translation along a single rotation axis is otherwise unobservable.
    """
    B = np.asarray(base_from_flange, dtype=float)
    n = len(B)
    if n < 3:
        raise ShapesilError(f"{what}: {n} usable pose(s); hand-eye calibration needs at least 3")
    i, j = np.triu_indices(n, 1)
    rel_R = np.einsum("nki,nkj->nij", B[i, :3, :3], B[j, :3, :3])  # R_i^T R_j
    angles = np.degrees(_rotation_angles(rel_R))
    moving = angles > min_angle_deg
    if not moving.any():
        raise ShapesilError(f"{what}: the flange does not rotate between the poses (largest rotation "
                            f"{angles.max():.2g} deg); rotate it about at least two different axes")
    axes = _rotation_axes(rel_R[moving])
    cos = np.abs(axes @ axes.T).min()
    axis_spread = math.degrees(math.acos(min(1.0, float(cos))))
    if axis_spread < min_axis_deg:
        raise ShapesilError(f"{what}: all flange rotations between the poses are about one axis (within "
                            f"{axis_spread:.2g} deg); rotate it about at least two different axes")
    return axis_spread


def board_poses(camera, detections, board, units):
    """camera_from_target (N, 4, 4) in ``units`` and per-view RMS (N,) px for found boards (IPPE + LM)."""
    import cv2

    obj_all = board.object_points(units)
    poses, errs = [], []
    for d in detections:
        obj = obj_all[d.ids]
        img = d.corners
        ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            raise ShapesilError(f"{d.path}: could not compute the board pose")
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rvec, tvec)
        T = make_transform(_rodrigues(rvec), np.asarray(tvec, float).ravel())
        proj = camera.project((obj @ T[:3, :3].T) + T[:3, 3])
        poses.append(T)
        errs.append(float(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=1)))))
    return np.array(poses), np.array(errs)


def solve_closed_form(base_from_flange, camera_from_target, method):
    """flange_from_camera (4, 4) by one of OpenCV's methods, or None if it returned nonsense."""
    import cv2

    flag = getattr(cv2, f"CALIB_HAND_EYE_{method.upper()}")
    B, C = np.asarray(base_from_flange), np.asarray(camera_from_target)
    try:
        R, t = cv2.calibrateHandEye([b[:3, :3] for b in B], [b[:3, 3].reshape(3, 1) for b in B],
                                    [c[:3, :3] for c in C], [c[:3, 3].reshape(3, 1) for c in C], method=flag)
    except cv2.error:
        return None
    X = make_transform(np.asarray(R, float), np.asarray(t, float).ravel())
    try:
        check_rigid(X, method, tol=1e-6)
    except ShapesilError:
        return None
    return X


def target_samples(base_from_flange, flange_from_camera, camera_from_target):
    """base_from_target per sample: (N, 4, 4) = base_from_flange @ flange_from_camera @ camera_from_target."""
    return np.einsum("nij,jk,nkl->nil", base_from_flange, flange_from_camera, camera_from_target)


def mean_transform(T):
    """Mean of (N, 4, 4) rigid transforms: mean translation, chordal mean rotation."""
    T = np.asarray(T, dtype=float)
    U, _, Vt = np.linalg.svd(T[:, :3, :3].sum(axis=0))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return make_transform(R, T[:, :3, 3].mean(axis=0))


def spread(samples, points, mm_per_unit):
    """How far the base_from_target samples (N, 4, 4) scatter about their mean.

    points : (M, 3) board corners (target frame); returns translation of the
    target origin (rms, max, mm), rotation (rms, max, deg) and ``board_rms_mm``,
    the RMS distance of every board corner from its mean position, which
    combines both and does not depend on where the target origin is.
    """
    ref = mean_transform(samples)
    dt = np.linalg.norm(samples[:, :3, 3] - ref[:3, 3], axis=1) * mm_per_unit
    ang = np.degrees(_rotation_angles(np.einsum("nij,kj->nik", samples[:, :3, :3], ref[:3, :3])))
    pts = np.einsum("nij,mj->nmi", samples[:, :3, :3], points) + samples[:, None, :3, 3]
    ref_pts = points @ ref[:3, :3].T + ref[:3, 3]
    dp = np.linalg.norm(pts - ref_pts, axis=2) * mm_per_unit
    return {
        "translation_rms_mm": float(np.sqrt(np.mean(dt ** 2))), "translation_max_mm": float(dt.max()),
        "rotation_rms_deg": float(np.sqrt(np.mean(ang ** 2))), "rotation_max_deg": float(ang.max()),
        "board_rms_mm": float(np.sqrt(np.mean(dp ** 2))),
    }


def axxb_error(base_from_flange, camera_from_target, flange_from_camera, mm_per_unit):
    """Mean residual of A X = X B over all pairs of samples.

    A = flange_i_from_flange_j, B = camera_i_from_camera_j; the residual of a
    pair is (A X)^-1 (X B): its rotation angle (deg) and translation (mm).
    """
    Bf, C, X = np.asarray(base_from_flange), np.asarray(camera_from_target), np.asarray(flange_from_camera)
    i, j = np.triu_indices(len(Bf), 1)
    A = np.einsum("nij,njk->nik", _invert_all(Bf[i]), Bf[j])
    Bc = np.einsum("nij,njk->nik", C[i], _invert_all(C[j]))
    AX = np.einsum("nij,jk->nik", A, X)
    XB = np.einsum("ij,njk->nik", X, Bc)
    E = np.einsum("nij,njk->nik", _invert_all(AX), XB)
    return {"rotation_mean_deg": float(np.degrees(_rotation_angles(E[:, :3, :3])).mean()),
            "translation_mean_mm": float(np.linalg.norm(E[:, :3, 3], axis=1).mean() * mm_per_unit),
            "pairs": int(len(i))}


def _rt(T):
    return np.concatenate([rotvec_from_matrix(T[:3, :3]), T[:3, 3]])


def _T(v):
    return make_transform(matrix_from_rotvec(v[:3]), v[3:6])


def chain_residuals(base_from_flange, flange_from_camera, base_from_target, camera, observations):
    """Pixel residuals (sum M_i, 2) of every corner through the kinematic chain.

    observations : list of (object_points (M_i, 3), corners (M_i, 2)) per sample;
    the model is camera_from_target = inv(X) @ inv(base_from_flange_i) @ base_from_target.
    """
    cam_from_target = np.einsum("ij,njk,kl->nil", invert(flange_from_camera), _invert_all(base_from_flange),
                                base_from_target)
    out = []
    for T, (obj, img) in zip(cam_from_target, observations):
        p = obj @ T[:3, :3].T + T[:3, 3]
        z = p[:, 2:3]
        z = np.where(z > 1e-9, z, 1e-9)  # behind the camera: keep finite, LM moves away
        out.append(camera.normalized_to_pixels(p[:, :2] / z) - img)
    return np.concatenate(out)


def refine_handeye(base_from_flange, observations, camera, flange_from_camera, base_from_target, refine_camera):
    """Least-squares refinement of flange_from_camera and base_from_target (and fx, fy, cx, cy).

    Minimises the reprojection error of every corner through
    base_from_flange_i (taken as exact). Returns (X, base_from_target, camera, rms px).
    """
    from scipy.optimize import least_squares

    def unpack(v):
        cam = camera
        if refine_camera:
            K = camera.K.copy()
            K[0, 0], K[1, 1], K[0, 2], K[1, 2] = v[12:16]
            cam = Camera(camera.width, camera.height, K, camera.dist)
        return _T(v[:6]), _T(v[6:12]), cam

    def fun(v):
        X, T, cam = unpack(v)
        return chain_residuals(base_from_flange, X, T, cam, observations).ravel()

    x0 = np.concatenate([_rt(flange_from_camera), _rt(base_from_target)]
                        + ([camera.K[[0, 1, 0, 1], [0, 1, 2, 2]]] if refine_camera else []))
    sol = least_squares(fun, x0, method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12, max_nfev=2000)
    X, T, cam = unpack(sol.x)
    r = sol.fun.reshape(-1, 2)
    return X, T, cam, float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))


def _rms(r):
    return float(np.sqrt(np.mean(np.sum(np.asarray(r).reshape(-1, 2) ** 2, axis=1))))


def calibrate_handeye(base_from_flange, detections, camera, board, units, method="auto", refine="auto",
                      what="poses"):
    """Solve flange_from_camera from robot poses and board detections (found ones only).

    base_from_flange : (N, 4, 4) in ``units``; detections : N found Detections,
    paired in order. ``method``: one of HANDEYE_METHODS, or "auto" = the one whose
    base_from_target samples scatter least (``board_rms_mm``). ``refine``: "none"
    (the closed-form result), "pose" (flange_from_camera and base_from_target by
    reprojection error), "camera" (also fx, fy, cx, cy), "auto" ("pose", and
    "camera" only if that at least halves the reprojection error and moves the
    focal length by less than 5%: then the camera's own calibration, not the
    robot, was the larger error).

    Returns a dict with flange_from_camera, base_from_target (4, 4, ``units``),
    camera (Camera used), method, refine, per-method results, spread, axxb,
    reprojection_rms_px, per_view_rms_px.
    """
    B = np.asarray(base_from_flange, dtype=float)
    if method != "auto" and method not in HANDEYE_METHODS:
        raise ShapesilError(f"unknown hand-eye method {method!r} (auto or one of {', '.join(HANDEYE_METHODS)})")
    if refine not in REFINE_MODES:
        raise ShapesilError(f"unknown refinement {refine!r} (one of {', '.join(REFINE_MODES)})")
    if len(B) != len(detections):
        raise ShapesilError(f"{len(B)} poses but {len(detections)} board detections")
    check_motion(B, what)
    mm = unit_factor(units, "mm")
    points = board.object_points(units)
    C, view_err = board_poses(camera, detections, board, units)
    observations = [(points[d.ids], d.corners) for d in detections]

    per_method = {}
    for m in HANDEYE_METHODS:
        X = solve_closed_form(B, C, m)
        if X is None:
            per_method[m] = {"failed": True}
            continue
        samples = target_samples(B, X, C)
        per_method[m] = {"flange_from_camera": X, "spread": spread(samples, points, mm),
                         "axxb": axxb_error(B, C, X, mm),
                         "reprojection_rms_px": _rms(chain_residuals(B, X, mean_transform(samples), camera, observations))}
    ok = [m for m in HANDEYE_METHODS if not per_method[m].get("failed")]
    if not ok:
        raise ShapesilError(f"{what}: every hand-eye method failed on these poses")
    if method == "auto":
        chosen = min(ok, key=lambda m: per_method[m]["spread"]["board_rms_mm"])
    elif per_method[method].get("failed"):
        raise ShapesilError(f"{what}: the {method} method failed on these poses; try --method auto")
    else:
        chosen = method
    X0 = per_method[chosen]["flange_from_camera"]
    T0 = mean_transform(target_samples(B, X0, C))

    notes = []
    cam = camera
    if refine == "none":
        X, T, done = X0, T0, "none"
    else:
        X, T, _, rms_pose = refine_handeye(B, observations, camera, X0, T0, False)
        done = "pose"
        if refine in ("camera", "auto"):
            Xc, Tc, camc, rms_cam = refine_handeye(B, observations, camera, X, T, True)
            focal_change = abs(camc.focal / camera.focal - 1)
            if refine == "camera" or (rms_cam <= CAMERA_REFINE_GAIN * rms_pose
                                      and focal_change < CAMERA_REFINE_MAX_FOCAL_CHANGE):
                X, T, cam, done = Xc, Tc, camc, "camera"
                notes.append(f"refined fx, fy, cx, cy with the robot poses: reprojection error "
                             f"{rms_pose:.3g} -> {rms_cam:.3g} px, focal length changed {100 * focal_change:.3g}%")
            else:
                notes.append(f"kept the camera's intrinsics: refining them too changes the reprojection error "
                             f"only {rms_pose:.3g} -> {rms_cam:.3g} px (robot pose error dominates)")
    if cam is not camera:
        C, view_err = board_poses(cam, detections, board, units)
    samples = target_samples(B, X, C)
    return {
        "flange_from_camera": X, "base_from_target": T, "camera": cam, "camera_refined": cam is not camera,
        "method": chosen, "refine": done, "methods": per_method, "notes": notes,
        "spread": spread(samples, points, mm), "axxb": axxb_error(B, C, X, mm),
        "reprojection_rms_px": _rms(chain_residuals(B, X, T, cam, observations)),
        "per_view_rms_px": view_err, "samples": samples,
    }


def pose_summary(T):
    """{translation [x, y, z], quaternion_xyzw [x, y, z, w]} of a (4, 4), w >= 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    if q[3] < 0:
        q = -q
    return {"translation": [clean_float(v) for v in T[:3, 3]], "quaternion_xyzw": [clean_float(v) for v in q]}


def _matrix(T):
    return [[clean_float(v) for v in row] for row in np.asarray(T)]


def _metrics(d):
    return {k: (clean_float(v, 6) if isinstance(v, float) else v) for k, v in d.items()}


def board_plane(base_from_target, base_from_camera, thickness=0.0):
    """The plane of the calibration board in the base frame, as a support plane.

    (4,) [nx, ny, nz, d] (n.x + d = 0, unit n) through the board's corners
    (its z = 0 plane), with n towards the side the cameras saw it from (the
    side objects stand on); ``thickness`` (same length unit) moves it down by
    that much, for objects placed on the table after the board was taken away.
    ``base_from_camera`` (N, 4, 4): the calibration views' camera poses.
    """
    T = np.asarray(base_from_target, float)
    n = T[:3, 2].copy()
    origins = np.asarray(base_from_camera, float)[:, :3, 3]
    if float(np.mean((origins - T[:3, 3]) @ n)) < 0:
        n = -n
    n /= np.linalg.norm(n)
    return np.append(n, -float(n @ T[:3, 3]) + float(thickness))


def run_calibrate_handeye(camera_path, poses_path, images, output, board=None, method="auto", refine="auto",
                          pose_units=None, units=None, jobs=2, overwrite=False, progress=None, record_plane=False,
                          board_thickness=0.0):
    """Eye-in-hand calibration from files; writes ``output`` (shapesil.handeye/1).

    camera_path : shapesil.camera/1; poses_path : matrix text, E6POS text or views.json
    (see stages.formats.robot_poses); images : paired in order with the poses (may be empty
    when the views.json records its images); board : defaults to the one in the
    camera file. ``units`` of the output default to the poses' unit. With
    ``record_plane`` the board's plane (``board_plane``; the board lay on the
    table the objects will stand on) is written as ``support_plane``, for
    ``capture --support-plane``. Returns the written document.
    """
    output = Path(output)
    check_output(output, overwrite, inputs=[camera_path, poses_path] + list(images))
    camera, board, poses, images, units_out = _handeye_inputs(camera_path, poses_path, images, board, pose_units, units)
    detections = detect_images(images, board, jobs, progress)
    for d in detections:
        if (d.width, d.height) != (camera.width, camera.height):
            raise ShapesilError(f"{d.path}: image is {d.width}x{d.height} but the camera in {camera_path} "
                                f"is {camera.width}x{camera.height}")
    used = [i for i, d in enumerate(detections) if d.found]
    for i, d in enumerate(detections):
        if not d.found:
            log.warning("warning: %s: %s; dropping its pose (%s)", d.path, d.reason, poses.labels[i])
    B = poses.base_from_flange[used]
    res = calibrate_handeye(B, [detections[i] for i in used], camera, board, poses.units, method, refine,
                            what=f"{poses_path}")
    for note in res["notes"]:
        log.info("%s", note)
    doc = handeye_document(res, detections, poses, board, units_out, camera_path, poses_path, output.parent)
    doc["options"] = {"method": method, "refine": refine, "pose_units": pose_units, "units": units,
                      "board": board.to_dict()}
    doc["software"] = f"shapesil {__version__} calibrate handeye"
    if record_plane:
        f = unit_factor(poses.units, units_out)
        X = scale_translation(res["flange_from_camera"], f)
        T = scale_translation(res["base_from_target"], f)
        base_from_camera = np.einsum("nij,jk->nik", scale_translation(B, f), X)
        plane = board_plane(T, base_from_camera, board_thickness)
        doc["support_plane"] = [clean_float(v) for v in plane]
        doc["support_plane_note"] = ("the calibration board's plane in the base frame, normal towards the cameras"
                                     + (f", moved down by the board's thickness {board_thickness:g} {units_out}"
                                        if board_thickness else "") + "; pass it to capture --support-plane")
    write_json(output, doc)
    return doc


def _handeye_inputs(camera_path, poses_path, images, board, pose_units, units):
    """(camera, board, poses, images, output unit) read and checked for ``run_calibrate_handeye``."""
    camera, cam_doc = read_camera(camera_path)
    if board is None:
        if "board" not in cam_doc:
            raise ShapesilError(f"{camera_path}: records no board; give --board and --square")
        board = Board.from_dict(cam_doc["board"], f"{camera_path}: board")
    poses = read_poses(poses_path, pose_units)
    images = [Path(p) for p in images]
    if not images:
        if poses.kind == "views" and all(p is not None for p in poses.images):
            images = list(poses.images)
        else:
            raise ShapesilError(f"{poses_path}: no images given (list them after the options, in the order of the poses)")
    if len(images) != len(poses):
        raise ShapesilError(f"{poses_path}: has {len(poses)} poses but {len(images)} images were given; "
                            "the i-th image pairs with the i-th pose")
    units_out = units or poses.units
    if units_out not in UNITS:
        raise ShapesilError(f"unknown length unit {units_out!r} (use one of {', '.join(UNITS)})")
    if board.symmetric:
        log.warning("warning: a %dx%d chessboard looks the same turned by 180 degrees, so its origin can flip "
                    "between views; prefer a board with an odd and an even number of corners", board.cols, board.rows)
    return camera, board, poses, images, units_out


def handeye_document(res, detections, poses, board, units_out, camera_path, poses_path, out_dir):
    """The shapesil.handeye/1 document of a ``calibrate_handeye`` result (lengths in ``units_out``;
    paths relative to ``out_dir``), without its options and software stamp."""
    f = unit_factor(poses.units, units_out)
    X = scale_translation(res["flange_from_camera"], f)
    T = scale_translation(res["base_from_target"], f)
    samples = []
    k = 0
    for i, d in enumerate(detections):
        entry = {"image": rel(d.path.resolve(), out_dir.resolve()), "pose": poses.labels[i], "used": d.found}
        if d.found:
            entry["reprojection_rms_px"] = clean_float(res["per_view_rms_px"][k], 6)
            k += 1
        else:
            entry["reason"] = d.reason
        samples.append(entry)
    methods = {}
    for m, r in res["methods"].items():
        if r.get("failed"):
            methods[m] = {"failed": True}
        else:
            methods[m] = {"flange_from_camera": _matrix(scale_translation(r["flange_from_camera"], f)),
                          "spread": _metrics(r["spread"]), "axxb": _metrics(r["axxb"]),
                          "reprojection_rms_px": clean_float(r["reprojection_rms_px"], 6)}
    doc = {
        "format": format_string("handeye"),
        "units": units_out,
        "flange_from_camera": _matrix(X),
        "flange_from_camera_pose": pose_summary(X),
        "base_from_target": _matrix(T),
        "base_from_target_pose": pose_summary(T),
        "method": res["method"],
        "refine": res["refine"],
        "camera": res["camera"].to_dict() | {"dist": [clean_float(v) for v in res["camera"].dist]},
        "camera_refined": res["camera_refined"],
        "camera_file": rel(Path(camera_path).resolve(), out_dir.resolve()),
        "residuals": {
            "spread": _metrics(res["spread"]),
            "axxb": _metrics(res["axxb"]),
            "reprojection_rms_px": clean_float(res["reprojection_rms_px"], 6),
        },
        "samples_used": k,
        "methods": methods,
        "notes": res["notes"],
        "poses": {"file": rel(Path(poses_path).resolve(), out_dir.resolve()), "kind": poses.kind, "units": poses.units},
        "samples": samples,
        "board": board.to_dict(),
    }
    doc["camera"]["K"] = _matrix(res["camera"].K)
    return doc
