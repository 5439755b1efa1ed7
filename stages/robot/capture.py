"""capture: record the views a reconstruction needs — with a robot and camera, or from files.

``run_capture`` writes ``CAPTURE_DIR/views.json`` (``shapesil.views/1``) that
``segment`` and ``carve`` take as it is.

With a robot (``RobotCapture``): plan the viewing poses (``view_planning``), turn
each into a flange target through ``handeye.json``, command the arm through its
driver (``driver``: the KUKA one in ``kuka_robot``, or any ``--robot-driver``),
confirm arrival against the pose it reports, take an image (``netcam``), and
record per view the image, the commanded and the reached pose (E6POS text and
``base_from_flange``), timestamps and ``world_from_camera`` from the reached pose
and the calibration. ``views.json`` is rewritten (atomically) after every view,
so an interrupted or failed capture keeps what it has, and ``resume=True``
continues it with the plan and calibration it started with. When a view had to
be taken at a rotated azimuth the capture ends with a warning that the views are
not the planned (orthogonal) set, with their angles and coverage.

From recorded files (``RecordedCapture``, see ``recorded``): images plus flange
poses and a calibration, or camera matrices (Middlebury ``*_par.txt``, 3x4
projection matrices, COLMAP text models).
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stages import __version__
from stages.errors import ShapesilError
from stages.formats.calibration_files import read_calibration
from stages.formats.fileformats import (
    atomic_dir,
    check_not_input,
    check_output,
    load_json,
    read_json,
    rel,
    resolve,
    write_bytes,
    write_json,
)
from stages.formats.recorded import RecordedCapture, views_from_dir  # noqa: F401  (RecordedCapture: its old home)
from stages.formats.viewset import View, ViewSet, views_to_dict
from stages.geometry.camera_model import Camera
from stages.geometry.poses import check_rigid, format_e6pos, matrix_to_e6pos, mm_per_unit
from stages.robot.netcam import CameraSettings
from stages.robot.view_planning import (
    ORTHO_ELEVATION_DEG,
    PlannedView,
    Workspace,
    default_azimuth0,
    flange_target,
    framing_distance,
    plan_in_workspace,
    retry_offsets,
    target_from_overview,
)
from stages.stage_options import option

log = logging.getLogger("shapesil")


# --- options ---------------------------------------------------------------------

@dataclass
class PlanOptions:
    """How to choose the views. ``target``/``distance`` are in the calibration's unit, world frame."""

    SECTION = "views"
    target: tuple | None = option(None, "Object centre, world frame, in the calibration's unit (default: from an "
                                  "overview image).", count=3, metavar="X,Y,Z")
    distance: float | None = option(None, "Camera-to-target distance, in the calibration's unit.", kind="float",
                                    min=1e-9)
    n_views: int = option(3, "Number of views on the ring (3: mutually orthogonal).", flag="--view-count", min=3,
                          aliases=("--views",))
    azimuth0_deg: float | None = option(None, "Azimuth of the first view, deg (default: towards the robot).",
                                        flag="--azimuth", kind="float")
    elevation_deg: float = option(ORTHO_ELEVATION_DEG, "Elevation of the ring, deg (35.26: orthogonal views from "
                                  "above).", flag="--elevation", min=-89, max=89)
    poses_file: Path | None = option(None, "Explicit flange poses (4x4 per line, E6POS per line, or a views.json).",
                                     flag="--poses", kind="path")
    pose_units: str | None = option(None, "Unit of a 4x4-per-line poses file (default m).", choices=("m", "mm"))
    retry_step_deg: float = option(15.0, "Azimuth step of the retries, deg.", flag="--retry-step", min=1e-6)
    retries: int = option(4, "Rotated azimuths tried for a view the robot cannot reach.", min=0)
    table_z: float = option(0.0, "Height of the table in the world frame (overview estimate).")
    fill: float = 0.4                        # overview: the object's bounding sphere spans this much of the frame

    def to_dict(self):
        return {"target": None if self.target is None else [float(v) for v in self.target],
                "distance": self.distance, "n_views": self.n_views, "azimuth0_deg": self.azimuth0_deg,
                "elevation_deg": self.elevation_deg, "poses_file": None if self.poses_file is None else str(self.poses_file),
                "retry_step_deg": self.retry_step_deg, "retries": self.retries}


@dataclass
class RobotCapture:
    """Everything ``run_capture`` needs for a capture with the robot."""

    robot: object                      # kuka_robot.RobotConfig, or a driver.RobotDriver instance
    intrinsics: Path | None = None     # camera.json (None on --resume: the capture's own copy)
    handeye: Path | None = None        # handeye.json (idem)
    camera: CameraSettings = field(default_factory=CameraSettings)
    camera_password: str | None = None
    plan: PlanOptions = field(default_factory=PlanOptions)
    workspace: Workspace = field(default_factory=Workspace)
    camera_factory: object = None      # tests: callable(index) -> VideoCapture for usb:N
    robot_model: Path | None = None    # URDF whose joint limits the workspace check applies
    model_base: str = "base_link"
    model_tip: str = "tool0"


def _sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _iso(t):
    return datetime.datetime.fromtimestamp(t, datetime.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


# --- the output folder ---------------------------------------------------------------

def _prepare_output(out_dir, overwrite, resume):
    """Check and create the capture folder; returns the existing views.json document on resume."""
    out_dir = Path(out_dir)
    views_json = out_dir / "views.json"
    if resume and not views_json.is_file():
        if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
            raise ShapesilError(f"{out_dir}: nothing to resume (no views.json) and not empty; choose another folder")
        log.info("%s: nothing to resume yet; starting the capture", out_dir)
        resume = False
    if resume:
        doc = load_json(views_json)
        cap = doc.get("capture") if isinstance(doc, dict) else None
        if not isinstance(cap, dict) or cap.get("source") != "robot":
            raise ShapesilError(f"{views_json}: not a robot capture made by shapesil capture; cannot resume it")
        read_json(views_json, "views")   # format and schema check
        return doc
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        if not out_dir.is_dir():
            raise ShapesilError(f"{out_dir}: exists and is not a folder")
        if not overwrite:
            raise ShapesilError(f"{out_dir}: already exists (use --overwrite to replace it, or --resume to continue "
                                "an interrupted capture)")
        if not out_dir.is_dir() or not views_json.is_file():
            raise ShapesilError(f"{out_dir}: is not a capture folder (no views.json); refusing to delete it for --overwrite")
        _remove_previous_capture(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return None


def _remove_previous_capture(out_dir):
    """--overwrite: remove what an earlier capture wrote here (views.json, its images and
    calibration copies), nothing else in the folder."""
    views_json = out_dir / "views.json"
    try:
        doc = load_json(views_json)
    except ShapesilError:
        doc = {}
    owned = [views_json]
    for v in (doc.get("views") or []) if isinstance(doc, dict) else []:
        if isinstance(v, dict) and isinstance(v.get("image"), str):
            owned.append(resolve(views_json, v["image"]))
    cap = doc.get("capture") if isinstance(doc, dict) else None
    cap = cap if isinstance(cap, dict) else {}
    calib = cap.get("calibration") if isinstance(cap.get("calibration"), dict) else {}
    plan = cap.get("plan") if isinstance(cap.get("plan"), dict) else {}
    overview = plan.get("overview") if isinstance(plan.get("overview"), dict) else {}
    refs = [calib.get("camera"), calib.get("handeye"), overview.get("image")]
    owned += [resolve(views_json, r) for r in refs if isinstance(r, str)]
    root = out_dir.resolve()
    for f in owned:
        f = Path(f)
        if f.is_file() and f.resolve().is_relative_to(root):
            f.unlink()
    for d in sorted((p for p in out_dir.rglob("*") if p.is_dir()), key=lambda p: len(p.parts), reverse=True):
        if not any(d.iterdir()):
            d.rmdir()


class _Recorder:
    """Keeps views.json up to date in the capture folder (atomic rewrite after each change)."""

    def __init__(self, out_dir, calib, header):
        self.dir = Path(out_dir)
        self.path = self.dir / "views.json"
        self.calib = calib
        self.header = header
        self.views = []

    def add(self, view):
        self.views = [v for v in self.views if v.name != view.name] + [view]

    def save(self, complete=False):
        self.header["complete"] = bool(complete)
        self.header["views_done"] = len(self.views)
        self.header["updated"] = _iso(time.time())
        if complete:
            self.header["finished"] = self.header["updated"]
        order = {v["name"]: i for i, v in enumerate(self.header["plan"]["views"])}
        views = sorted(self.views, key=lambda v: order.get(v.name, len(order)))
        doc = views_to_dict(ViewSet(views, self.calib.units), self.dir)
        doc = {"format": doc["format"], "units": doc["units"], "capture": self.header, "views": doc["views"]}
        write_json(self.path, doc)


def _view_from_record(d, out_dir, calib):
    """A View rebuilt from its views.json entry (on resume)."""
    extra = {k: v for k, v in d.items() if k not in ("name", "camera", "world_from_camera", "image", "silhouette")}
    return View(d["name"], Camera.from_dict(d["camera"], f"view {d['name']!r} camera"),
                check_rigid(d["world_from_camera"], f"view {d['name']!r} world_from_camera"),
                resolve(out_dir / "views.json", d["image"]) if d.get("image") else None, None, extra)


# --- the robot capture -----------------------------------------------------------------

def _camera_for(rc, calib):
    from stages.robot.netcam import open_camera

    c = rc.camera
    timeout = (min(3.0, c.timeout_s), c.timeout_s)
    return open_camera(c.spec, c.url, c.user, rc.camera_password,
                       (calib.camera.width, calib.camera.height), timeout, c.retries, rc.camera_factory)


def _units_scale(calib):
    return mm_per_unit(calib.units, f"{calib.handeye_path}: units")


def _driver_for(rc):
    from stages.robot.driver import RobotDriver
    from stages.robot.kuka_robot import KukaRobot, RobotConfig

    if isinstance(rc.robot, RobotConfig):
        return KukaRobot(rc.robot)
    if isinstance(rc.robot, RobotDriver) or all(callable(getattr(rc.robot, m, None)) for m in
                                                ("connect", "current_pose", "move_to", "stop", "close")):
        return rc.robot
    raise ShapesilError(f"capture: {rc.robot!r} is neither a KUKA configuration nor a robot driver")


def _settings(robot):
    from stages.robot.driver import MotionSettings

    return getattr(robot, "settings", None) or MotionSettings()


def _to_units(T_mm, s):
    T = np.array(T_mm, float)
    T[:3, 3] /= s
    return T


def _to_mm(T_units, s):
    T = np.array(T_units, float)
    T[:3, 3] *= s
    return T


def _plan(rc, calib, robot, camera, report, out_dir):
    """The list of PlannedViews and the plan's record (target, distance, rotation...)."""
    p = rc.plan
    s = _units_scale(calib)
    if p.poses_file is not None:
        from stages.formats.robot_poses import read_poses

        poses = read_poses(p.poses_file, p.pose_units)
        mats = [_to_units(T, s) for T in poses.in_units("mm")]
        views = []
        for i, T in enumerate(mats):
            wfc = calib.world_from_base @ T @ calib.flange_from_camera
            views.append(PlannedView(f"view_{i:02d}", None, None, wfc))
        if len(views) < 2:
            raise ShapesilError(f"{p.poses_file}: has {len(views)} pose(s); a capture needs at least 2 views")
        for v in views:
            reason = rc.workspace.violation(_to_mm(flange_target(v.world_from_camera, calib.flange_from_camera,
                                                                 calib.world_from_base), s))
            if reason:
                raise ShapesilError(f"{p.poses_file}: {v.name} is outside the workspace ({reason})")
        return views, {"kind": "poses", "poses_file": str(p.poses_file)}
    overview = None
    target, distance = p.target, p.distance
    if target is None:
        target, radius, overview = _target_from_overview(rc, calib, robot, camera, out_dir, report)
        if distance is None:
            distance = framing_distance(radius, calib.camera, p.fill)
            report(f"overview: object near {_fmt(target)} {calib.units}, radius ~{radius:.3g}; distance {distance:.3g}")
    if distance is None:
        raise ShapesilError("--distance is needed with --target (how far the camera stays from the object)")
    az0 = p.azimuth0_deg if p.azimuth0_deg is not None else default_azimuth0(target, calib.world_from_base)
    # a ring of n views repeats every 360/n deg: rotations up to +-180/n deg cover every ring
    tries = 2 * math.ceil(180.0 / p.n_views / p.retry_step_deg)
    views, rotation = plan_in_workspace(target, distance, p.n_views, az0, p.elevation_deg, calib.flange_from_camera,
                                        calib.world_from_base, rc.workspace, s, p.retry_step_deg, tries)
    if rotation:
        report(f"plan: rotated the ring by {rotation:+g} deg to keep every view in the workspace")
    rec = {"kind": "ring", "target": [float(v) for v in target], "distance": float(distance),
           "n_views": p.n_views, "azimuth0_deg": float(az0), "rotation_deg": float(rotation),
           "elevation_deg": float(p.elevation_deg)}
    if overview:
        rec["overview"] = overview
    return views, rec


def _target_from_overview(rc, calib, robot, camera, out_dir, report):
    """Take an image from the current pose, segment it, and estimate where the object is."""
    pose = robot.current_pose()
    raw = pose.e6pos()
    s = _units_scale(calib)
    bff = _to_units(pose.base_from_flange, s)
    wfc = calib.world_from_base @ bff @ calib.flange_from_camera
    snap = camera.snapshot()
    path = out_dir / "images" / f"overview{snap.extension}"
    write_bytes(path, snap.data)
    mask = _segment_overview(snap.data, calib.camera)
    target, radius = target_from_overview(mask, calib.camera, wfc, rc.plan.table_z)
    report(f"overview: image {path.name} from the current pose {raw}")
    return target, radius, {"image": rel(path, out_dir), "e6pos": raw, "base_from_flange": bff.tolist(),
                            "world_from_camera": wfc.tolist(), "target": target.tolist(), "radius": float(radius)}


def _segment_overview(data, camera):
    """Silhouette of the overview image with the automatic segmentation of ``segment``."""
    import cv2

    from stages.segment import segment_images

    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    masks, _ = segment_images([image], "auto")
    return np.asarray(masks[0], bool)


def _attempt_azimuths(view, plan_opts):
    if view.azimuth_deg is None:
        return [None]
    return [0.0] + retry_offsets(plan_opts.retry_step_deg, plan_opts.retries)


def _capture_view(rc, calib, robot, camera, view, plan_rec, out_dir, index, total, report):
    """Move to one view (retrying at rotated azimuths), take the image; returns the View."""
    from stages.robot.driver import MoveNotReached, MoveRefused, RobotError, check_arrival
    from stages.robot.view_planning import view_pose

    s = _units_scale(calib)
    attempts = []
    result = None
    for offset in _attempt_azimuths(view, rc.plan):
        if offset is None:
            wfc, az = view.world_from_camera, None
        else:
            az = ((view.azimuth_deg + offset + 180.0) % 360.0) - 180.0
            wfc = view_pose(plan_rec["target"], plan_rec["distance"], az, view.elevation_deg)
        bff = flange_target(wfc, calib.flange_from_camera, calib.world_from_base)
        bff_mm = _to_mm(bff, s)
        label = view.name if offset in (None, 0.0) else f"{view.name} (azimuth {az:.0f} deg)"
        reason = rc.workspace.violation(bff_mm)
        if reason:
            attempts.append({"azimuth_deg": az, "result": f"outside the workspace: {reason}"})
            continue
        try:
            t0 = time.monotonic()
            result = robot.move_to(bff_mm, label)
            check_arrival(result, _settings(robot), label)
            elapsed = time.monotonic() - t0
            attempts.append({"azimuth_deg": az, "result": "reached"})
            break
        except MoveRefused as exc:
            attempts.append({"azimuth_deg": az, "result": f"refused: {exc}"})
            report(f"{label}: {exc}; trying a rotated azimuth" if offset is not None else f"{label}: {exc}")
        except MoveNotReached as exc:
            attempts.append({"azimuth_deg": az, "result": f"not reached: {exc}"})
            if exc.busy and not robot.wait_idle(_settings(robot).move_timeout_s):
                raise RobotError(f"{exc}; the robot is still busy with that move, so no other pose can be tried") from None
            report(f"{label}: {exc}; trying a rotated azimuth" if offset is not None else f"{label}: {exc}")
    if result is None:
        tried = "; ".join(("azimuth %.0f deg: " % a["azimuth_deg"] if a["azimuth_deg"] is not None else "") + a["result"]
                          for a in attempts)
        raise RobotError(f"{view.name}: no pose could be reached ({tried})")
    if rc.camera.settle_s > 0:
        time.sleep(rc.camera.settle_s)
    snap = camera.snapshot()
    reached = _to_units(result.reached.base_from_flange, s)
    dist, ang = result.errors
    wfc_reached = calib.world_from_base @ reached @ calib.flange_from_camera
    image_path = out_dir / "images" / f"{view.name}{snap.extension}"
    write_bytes(image_path, snap.data)
    extra = {
        "base_from_flange": reached.tolist(),
        "robot": {
            "commanded": {"e6pos": result.commanded.e6pos(),
                          "base_from_flange": _to_units(result.commanded.base_from_flange, s).tolist()},
            "reached": {"e6pos": result.reached.e6pos(), "base_from_flange": reached.tolist()},
            "arrival_error_mm": float(dist), "arrival_error_deg": float(ang),
            "seq": result.info.get("seq"), "driver": dict(result.info), "attempts": attempts,
        },
        "planned": {"azimuth_deg": az, "elevation_deg": view.elevation_deg,
                    "world_from_camera": np.asarray(wfc).tolist()},
        "timestamps": {"commanded": _iso(result.commanded_at), "reached": _iso(result.reached_at),
                       "image": _iso(snap.taken_at)},
        "image_info": snap.record(),
    }
    report(f"view {index}/{total} {view.name}: moved in {elapsed:.1f} s (within {dist:.2f} mm, "
           f"{ang:.2f} deg), image {snap.width}x{snap.height} {len(snap.data) // 1024} kB")
    return View(view.name, calib.camera, wfc_reached, image_path, None, extra)


def _fmt(v):
    return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"


def _copy_calibration(calib, out_dir):
    folder = out_dir / "calibration"
    folder.mkdir(parents=True, exist_ok=True)
    for src, name in ((calib.camera_path, "camera.json"), (calib.handeye_path, "handeye.json")):
        write_bytes(folder / name, Path(src).read_bytes())
    return {"camera": "calibration/camera.json", "handeye": "calibration/handeye.json",
            "camera_sha256": _sha256(folder / "camera.json"), "handeye_sha256": _sha256(folder / "handeye.json"),
            "camera_source": str(calib.camera_path), "handeye_source": str(calib.handeye_path)}


def _check_resume_calibration(rc, out_dir, stored):
    """On resume, use the capture's own calibration copies; given files must be the same."""
    for given, key in ((rc.intrinsics, "camera"), (rc.handeye, "handeye")):
        if given is not None and _sha256(given) != stored[f"{key}_sha256"]:
            raise ShapesilError(f"{given}: differs from the {key} calibration this capture started with "
                                f"({out_dir / stored[key]}); one capture uses one calibration")
    return read_calibration(out_dir / stored["camera"], out_dir / stored["handeye"])


def _check_resume_plan(rc, plan_rec, path):
    p = rc.plan
    if p.poses_file is not None and plan_rec.get("kind") != "poses":
        raise ShapesilError(f"{path}: this capture was planned as a ring of views; drop --poses to resume it")
    if plan_rec.get("kind") == "ring":
        if p.target is not None and not np.allclose(p.target, plan_rec["target"], atol=1e-9, rtol=1e-9):
            raise ShapesilError(f"{path}: this capture was planned around target {plan_rec['target']}; drop --target "
                                "to resume it, or start a new capture")
        if p.distance is not None and not math.isclose(p.distance, plan_rec["distance"]):
            raise ShapesilError(f"{path}: this capture was planned at distance {plan_rec['distance']}; drop --distance "
                                "to resume it, or start a new capture")


def run_robot_capture(rc, out_dir, overwrite=False, resume=False, report=None):
    """Capture with the robot into ``out_dir``; returns the views.json path.

    On any error or Ctrl-C views.json keeps the views taken so far, and the
    message says what the arm may still be doing (the driver's ``stop()``) and how
    to continue (``resume=True``, which first waits until the arm is idle).
    """
    from stages.robot.driver import ControllerError

    report = report or (lambda msg: None)
    out_dir = Path(out_dir)
    rc, calib, existing = _robot_capture_inputs(rc, out_dir, overwrite, resume)
    camera = _camera_for(rc, calib)
    robot = _driver_for(rc)
    recorder = None
    done_names = set()
    plan_views = []
    current = {"view": None}          # the view being taken, for the messages
    try:
        robot.connect()
        robot.check_ready()
        timeout = _settings(robot).move_timeout_s
        if not robot.wait_idle(timeout):   # before the first command (and after an interruption)
            raise ControllerError(f"robot: still busy with an earlier move after {timeout:g} s; wait for it to end "
                                  "(or restart the robot program), then run the capture again")
        if existing is not None:
            header = existing["capture"]
            recorder = _Recorder(out_dir, calib, header)
            plan_views, plan_rec, done_names = _resume_views(recorder, existing, out_dir, calib)
            if len(done_names) == len(plan_views):
                report(f"capture {out_dir} is already complete ({len(plan_views)} views); nothing to do")
                recorder.save(complete=True)
                return recorder.path
            header.setdefault("resumed", []).append(_iso(time.time()))
            report(f"resuming {out_dir}: {len(done_names)} of {len(plan_views)} views already taken")
        else:
            header = _new_header(rc, calib, robot, camera, out_dir)
            recorder = _Recorder(out_dir, calib, header)
            plan_views, plan_rec = _planned_views(rc, calib, robot, camera, report, out_dir)
            header["plan"] = plan_rec
        header["robot_server"] = getattr(robot, "server_name", None)
        recorder.save()
        todo = [v for v in plan_views if v.name not in done_names]
        for v in todo:
            current["view"] = v.name
            index = [p.name for p in plan_views].index(v.name) + 1
            view = _capture_view(rc, calib, robot, camera, v, plan_rec, out_dir, index, len(plan_views), report)
            recorder.add(view)
            header["camera"] = camera.describe()     # now with the auth scheme the camera asked for
            current["view"] = None
            recorder.save()
        warnings = check_view_set(recorder.views, plan_rec)
        for w in warnings:
            log.warning("warning: %s", w)
        header["warnings"] = warnings
        recorder.save(complete=True)
        return recorder.path
    except KeyboardInterrupt:
        _log_interrupted(robot, recorder, out_dir, existing, plan_views, current["view"])
        raise
    except ShapesilError as exc:
        raise _failed(exc, robot, recorder, out_dir, existing) from None
    finally:
        with contextlib.suppress(Exception):
            robot.close()
        close = getattr(camera, "close", None)
        if close:
            close()


def _robot_capture_inputs(rc, out_dir, overwrite, resume):
    """(rc with its robot model read, calibration, the earlier capture to resume or None); the
    calibration is read before the folder exists, so a bad file leaves nothing behind."""
    fresh = not (resume and (out_dir / "views.json").is_file())
    if fresh:
        if rc.intrinsics is None or rc.handeye is None:
            raise ShapesilError("a robot capture needs the camera calibration (--intrinsics camera.json) and the "
                                "hand-eye calibration (--handeye handeye.json)")
        check_not_input(out_dir, [rc.intrinsics, rc.handeye, getattr(rc.plan, "poses_file", None)], folder=True)
        calib = read_calibration(rc.intrinsics, rc.handeye)
    existing = _prepare_output(out_dir, overwrite, resume)
    if existing is not None:
        cap = existing["capture"]
        calib = _check_resume_calibration(rc, out_dir, cap["calibration"])
        _check_resume_plan(rc, cap["plan"], out_dir / "views.json")
    _units_scale(calib)
    if rc.robot_model is not None:
        import dataclasses

        from stages.robot.view_planning import read_urdf

        rc = dataclasses.replace(rc, workspace=dataclasses.replace(
            rc.workspace, model=read_urdf(rc.robot_model, rc.model_base, rc.model_tip)))
    return rc, calib, existing


def _resume_views(recorder, existing, out_dir, calib):
    """(planned views, plan record, names already taken) of an interrupted capture; the views
    whose image is there are added to ``recorder``."""
    for d in existing["views"]:
        v = _view_from_record(d, out_dir, calib)
        if v.image is not None and v.image.is_file():
            recorder.add(v)
    header = existing["capture"]
    plan_views = [PlannedView(d["name"], d.get("azimuth_deg"), d.get("elevation_deg"),
                              np.asarray(d["world_from_camera"], float)) for d in header["plan"]["views"]]
    return plan_views, header["plan"], {v.name for v in recorder.views}


def _new_header(rc, calib, robot, camera, out_dir):
    """The capture block of a new capture's views.json (copies the calibration into ``out_dir``)."""
    return {
        "source": "robot", "shapesil_version": __version__, "started": _iso(time.time()),
        "calibration": _copy_calibration(calib, out_dir),
        "world_from_base": calib.world_from_base.tolist(),
        "flange_from_camera": calib.flange_from_camera.tolist(),
        "robot": robot.describe(), "camera": camera.describe(), "settle_s": rc.camera.settle_s,
        "workspace": rc.workspace.to_dict(), "plan_options": rc.plan.to_dict(),
    }


def _planned_views(rc, calib, robot, camera, report, out_dir):
    """(planned views, plan record with each view's flange target as a matrix and as E6POS)."""
    plan_views, plan_rec = _plan(rc, calib, robot, camera, report, out_dir)
    s = _units_scale(calib)
    plan_rec["views"] = [{**v.to_dict(), "base_from_flange": flange_target(
        v.world_from_camera, calib.flange_from_camera, calib.world_from_base).tolist(),
        "e6pos": format_e6pos(matrix_to_e6pos(_to_mm(flange_target(
            v.world_from_camera, calib.flange_from_camera, calib.world_from_base), s)))} for v in plan_views]
    return plan_views, plan_rec


def _log_interrupted(robot, recorder, out_dir, existing, plan_views, view):
    """Ctrl-C: stop the arm, keep the views taken, say how to continue."""
    note = _stop_quietly(robot)
    _save_quietly(recorder)
    if recorder is None or "plan" not in recorder.header:
        _remove_unplanned(out_dir, existing)
        log.error("capture interrupted before the views were planned%s; nothing kept", f": {note}" if note else "")
        return
    left = [v.name for v in plan_views if v.name not in {w.name for w in recorder.views}]
    moving = f" while moving to {view}" if view else ""
    log.error("capture interrupted%s: %s; kept %d of %s views in %s; continue with --resume, which %s, then "
              "takes %s", moving, note or "the arm was not given a move", len(recorder.views),
              _n_planned(recorder), out_dir, robot.resume_note(), ", ".join(left) or "nothing")


def _failed(exc, robot, recorder, out_dir, existing):
    """An error: stop the arm, keep the views taken; the error to raise, saying what was kept."""
    note = _stop_quietly(robot)
    _save_quietly(recorder)
    if recorder is None or "plan" not in recorder.header:
        _remove_unplanned(out_dir, existing)
    kept = len(recorder.views) if recorder else 0
    extra = f"; {note}" if note else ""
    if recorder is not None and recorder.header.get("plan"):
        return type(exc)(f"{exc}{extra} (kept {kept} of {_n_planned(recorder)} views in {out_dir}; continue with "
                         "--resume)")
    return type(exc)(f"{exc}{extra}")


def _stop_quietly(robot):
    """The driver's stop(): what the arm may still do; never raises (a driver that does is reported)."""
    try:
        return str(robot.stop() or "")
    except BaseException as exc:  # a second Ctrl-C, or a driver that breaks its promise
        return f"could not stop the robot ({type(exc).__name__}: {exc}); check it"


def check_view_set(views, plan_rec):
    """Warnings (list of str) when the views taken are not the planned set (a view taken at a rotated azimuth).

    Says which views moved and by how much, the angles between the viewing
    directions taken and planned, and the view coverage (1 for three mutually
    orthogonal views; see ``confidence.view_coverage``).
    """
    from stages.confidence import view_coverage

    if plan_rec.get("kind") != "ring" or not views:
        return []
    planned = {d["name"]: d for d in plan_rec.get("views", [])}
    moved = []
    for v in views:
        p = planned.get(v.name)
        used = (v.extra.get("planned") or {}).get("azimuth_deg")
        if p is None or used is None or p.get("azimuth_deg") is None:
            continue
        off = ((float(used) - float(p["azimuth_deg"]) + 180.0) % 360.0) - 180.0
        if abs(off) > 1e-6:
            moved.append((v.name, float(used), float(p["azimuth_deg"]), off))
    if not moved:
        return []
    target = np.asarray(plan_rec["target"], float)
    names = [v.name for v in views if v.name in planned]
    taken = [v.world_from_camera for v in views if v.name in planned]
    plan_T = [np.asarray(planned[n]["world_from_camera"], float) for n in names]

    def angles(Ts):
        d = np.array([target - T[:3, 3] for T in Ts], float)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return [math.degrees(math.acos(np.clip(d[i] @ d[j], -1, 1))) for i in range(len(d)) for j in range(i + 1, len(d))]

    cov_taken, _ = view_coverage(taken, target)
    cov_plan, _ = view_coverage(plan_T, target)
    orthogonal = len(plan_T) == 3 and all(abs(a - 90.0) < 0.5 for a in angles(plan_T))
    what = "the planned mutually orthogonal set" if orthogonal else "the planned set"
    which = "; ".join(f"{n} at azimuth {u:.0f} deg instead of {p:.0f} deg ({o:+.0f})" for n, u, p, o in moved)
    return [f"the views are not {what}: {which} (the planned pose was refused or not reached); angles between the "
            f"viewing directions {', '.join(f'{a:.0f}' for a in angles(taken))} deg (planned "
            f"{', '.join(f'{a:.0f}' for a in angles(plan_T))}); view coverage {cov_taken:.2f} (planned "
            f"{cov_plan:.2f}). Give the robot's workspace (--shoulder, --min-reach, --max-reach, --min-height) so that "
            "the plan turns the whole ring instead, or retake the capture"]


def _remove_unplanned(out_dir, existing):
    """A capture that failed before its plan was written leaves nothing behind (nothing to resume)."""
    if existing is not None or (out_dir / "views.json").exists():
        return
    for name in ("calibration", "images"):
        shutil.rmtree(out_dir / name, ignore_errors=True)
    try:
        out_dir.rmdir()
    except OSError:
        pass


def _n_planned(recorder):
    try:
        return len(recorder.header["plan"]["views"])
    except (AttributeError, KeyError, TypeError):
        return "?"


def _save_quietly(recorder):
    if recorder is None or "plan" not in recorder.header:
        return
    try:
        recorder.save()
    except Exception as exc:  # keep the original error; this one is secondary
        log.error("could not update %s (%s)", recorder.path, exc)


# --- recorded datasets -------------------------------------------------------------------

def run_recorded_capture(rec, out_dir, overwrite=False, report=None):
    """Build CAPTURE_DIR/views.json from recorded images and poses; returns its path."""
    report = report or (lambda msg: None)
    out_dir = Path(out_dir)
    check_output(out_dir, overwrite, folder=True, input_folders=[rec.folder], command="capture",
                 inputs=[rec.poses_file, rec.intrinsics, rec.handeye, rec.select, rec.images])
    viewset, info = views_from_dir(rec)
    with atomic_dir(out_dir, overwrite, command="capture") as tmp:
        doc = views_to_dict(viewset, out_dir)
        doc = {"format": doc["format"], "units": doc["units"],
               "capture": {"source": "recorded", "shapesil_version": __version__, "created": _iso(time.time()),
                           "complete": True, **info},
               "views": doc["views"]}
        write_json(tmp / "views.json", doc)
    report(f"{len(viewset)} views from {rec.folder} ({info['kind']})")
    return out_dir / "views.json"


def run_capture(out_dir, robot=None, recorded=None, overwrite=False, resume=False, report=None, support_plane=None):
    """File-level entry: exactly one of ``robot`` (RobotCapture) or ``recorded`` (RecordedCapture).
    ``support_plane`` ((4,) [nx, ny, nz, d], world frame) is recorded in views.json."""
    if (robot is None) == (recorded is None):
        raise ShapesilError("capture: give either a robot capture or a recorded folder")
    if robot is not None:
        path = run_robot_capture(robot, out_dir, overwrite, resume, report)
    elif resume:
        raise ShapesilError("--resume applies to robot captures; --from-dir rebuilds views.json in one go")
    else:
        path = run_recorded_capture(recorded, out_dir, overwrite, report)
    if support_plane is not None:
        from stages.geometry.plane import plane_to_list

        doc = load_json(path)
        doc["support_plane"] = plane_to_list(support_plane)
        write_json(path, doc)
    return path
