"""The robot driver interface: what ``capture`` needs from an arm, and how a driver is loaded.

``capture`` drives any arm through five calls. A lab with another robot writes a
small class with them (examples: ``examples/ur_rtde_driver.py``,
``examples/command_driver.py``) and passes ``--robot-driver module:Class`` (or
``path/to/file.py:Class``, or the name of an entry point in the group
``shapesil.robot_drivers``). The built-in KUKA driver (``kuka_robot.KukaRobot``)
is one of them.

Poses are the flange in the robot base frame, ``base_from_flange``, a (4, 4)
float64 matrix with its translation in **mm** (whatever the calibration's unit).

    class MyArm(RobotDriver):
        def __init__(self, address, options, settings): ...
        def connect(self): ...                       # open the connection, check the arm is ready
        def current_pose(self) -> FlangePose: ...
        def move_to(self, base_from_flange_mm, label) -> MoveResult: ...
        def stop(self) -> str: ...                   # never raises; says what the arm is doing
        def close(self): ...

Errors: raise ``MoveRefused`` for a pose the arm cannot take (capture retries a
rotated view), ``MoveNotReached`` for one it did not reach in time or reached
short (``busy=True`` if the arm may still be moving), ``ControllerError`` when
the controller stopped or is not ready, ``RobotConnectionError`` when the link
is down; each with a one-line message. ``capture`` compares every reached pose
with the commanded one itself (``check_arrival``), so a driver only reports.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import sys
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stages.errors import ShapesilError
from stages.stage_options import option
from stages.geometry.poses import format_e6pos, matrix_to_e6pos

ENTRY_POINT_GROUP = "shapesil.robot_drivers"


class RobotError(ShapesilError):
    """The robot or its controller could not do what was asked."""


class RobotConnectionError(RobotError):
    """The robot's server cannot be reached or the connection was lost."""


class MoveRefused(RobotError):
    """The controller refused the target (outside reach or axis limits). Retryable elsewhere."""


class MoveNotReached(RobotError):
    """The robot did not arrive at the target in time or stopped short. Retryable elsewhere."""

    def __init__(self, message, busy=False):
        super().__init__(message)
        self.busy = busy


class ControllerError(RobotError):
    """The controller stopped the program or is not ready (mode, messages, override)."""


@dataclass
class MotionSettings:
    """What every driver is told: speed, how long a move may take, when a pose counts as reached
    (the ``[robot]`` options of ``capture``)."""

    SECTION = "robot"
    speed_percent: float = option(20.0, "PTP speed, percent of the axes' maximum.", flag="--speed", min=1, max=100)
    move_timeout_s: float = option(60.0, "Seconds a move may take.", flag="--move-timeout", min=0.1)
    position_tol_mm: float = option(1.0, "Arrival tolerance, mm.", flag="--position-tol", min=0.001)
    angle_tol_deg: float = option(0.5, "Arrival tolerance, deg.", flag="--angle-tol", min=0.001)
    poll_interval_s: float = option(0.05, "Seconds between two looks at the arm while it moves.", flag="--poll-interval",
                                    min=0.001, max=10)
    comm_timeout_s: float = option(10.0, "Seconds the controller may take to answer.", flag="--comm-timeout", min=0.1)


@dataclass
class FlangePose:
    """A flange pose: ``base_from_flange`` (4, 4) with mm, and the robot's own text for it if it has one."""

    base_from_flange: np.ndarray
    text: str | None = None

    def e6pos(self, digits=6):
        """The robot's text if it gave one (a KUKA $POS_ACT), else an E6POS string of the matrix."""
        return self.text if self.text else format_e6pos(matrix_to_e6pos(self.base_from_flange), digits)


@dataclass
class MoveResult:
    """What ``move_to`` reports: the pose commanded, the pose reached, when, and driver facts to record."""

    commanded: FlangePose
    reached: FlangePose
    commanded_at: float           # time.time()
    reached_at: float
    info: dict = field(default_factory=dict)   # e.g. {"request": 7, "seq": 3}; recorded in views.json

    @property
    def errors(self):
        return pose_error(self.commanded.base_from_flange, self.reached.base_from_flange)


def pose_error(Ta, Tb):
    """(translation mm, rotation deg) between two (4, 4) poses in mm (rotation compared as matrices)."""
    Ta, Tb = np.asarray(Ta, float), np.asarray(Tb, float)
    dt = float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]))
    c = (np.trace(Ta[:3, :3].T @ Tb[:3, :3]) - 1.0) / 2.0
    return dt, math.degrees(math.acos(max(-1.0, min(1.0, c))))


def check_arrival(result, settings, label, what="the reached pose"):
    """Raise MoveNotReached if ``result.reached`` is farther from the target than the tolerances."""
    dist, ang = result.errors
    if dist > settings.position_tol_mm or ang > settings.angle_tol_deg:
        raise MoveNotReached(f"robot reported {label} done but {what} is {dist:.2f} mm and {ang:.2f} deg from the "
                             f"target (tolerance {settings.position_tol_mm:g} mm, {settings.angle_tol_deg:g} deg)")
    return dist, ang


class RobotDriver(ABC):
    """One arm, as ``capture`` uses it. Subclasses take ``(address, options, settings)``.

    ``address`` is the ``--robot`` text (or None), ``options`` the
    ``--driver-option KEY=VALUE`` pairs as a dict of strings, ``settings`` a
    MotionSettings. Also a context manager (connect ... stop + close).
    """

    name = "driver"

    def __init__(self, address=None, options=None, settings=None):
        self.address = address
        self.options = dict(options or {})
        self.settings = settings or MotionSettings()

    @abstractmethod
    def connect(self):
        """Open the connection; raise RobotConnectionError (unreachable) or ControllerError (not ready)."""

    @abstractmethod
    def current_pose(self) -> FlangePose:
        """Where the flange is now."""

    @abstractmethod
    def move_to(self, base_from_flange_mm, label="target") -> MoveResult:
        """Move the flange to ``base_from_flange_mm`` (4, 4, mm); return when it is there (or raise)."""

    @abstractmethod
    def stop(self) -> str:
        """Stop commanding (and the arm, if the driver can); return one line saying what the arm may still do.

        Called on every error and on Ctrl-C; must not raise. An empty string means
        nothing is moving.
        """

    def close(self):
        """Release the connection. Must not raise."""

    def check_ready(self):
        """Raise ControllerError if the arm cannot move now (called before the capture starts)."""

    def wait_idle(self, timeout_s):
        """Wait until the arm has finished any move it was given; True if it has."""
        return True

    def resume_note(self):
        """What ``--resume`` will do first with this arm (one clause, for the Ctrl-C message)."""
        return "waits until the arm is idle"

    def describe(self):
        """A dict recorded in views.json (no secrets)."""
        return {"driver": f"{type(self).__module__}:{type(self).__qualname__}", "address": self.address,
                "options": dict(self.options)}

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc):
        try:
            self.stop()
        finally:
            self.close()
        return False


def parse_driver_options(pairs):
    """{KEY: VALUE} from ``KEY=VALUE`` strings (``--driver-option``)."""
    out = {}
    for p in pairs or ():
        key, sep, value = str(p).partition("=")
        if not sep or not key.strip():
            raise ShapesilError(f"--driver-option {p!r}: expected KEY=VALUE")
        out[key.strip()] = value
    return out


def load_driver_class(spec):
    """The driver class named by ``module:Class``, ``file.py:Class`` or an entry point name."""
    spec = str(spec).strip()
    if ":" not in spec:
        from importlib.metadata import entry_points

        eps = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == spec]
        if not eps:
            known = sorted(ep.name for ep in entry_points(group=ENTRY_POINT_GROUP))
            raise ShapesilError(f"--robot-driver {spec!r}: expected module:Class, path/to/file.py:Class or the name "
                                f"of an installed driver (entry points in {ENTRY_POINT_GROUP}: "
                                f"{', '.join(known) or 'none'})")
        try:
            cls = eps[0].load()
        except Exception as exc:
            raise ShapesilError(f"--robot-driver {spec!r}: cannot load entry point {eps[0].value} "
                                f"({type(exc).__name__}: {exc})") from None
        return _checked(cls, spec)
    module_name, _, class_name = spec.rpartition(":")
    if not module_name or not class_name:
        raise ShapesilError(f"--robot-driver {spec!r}: expected module:Class or path/to/file.py:Class")
    try:
        if module_name.endswith(".py") or "/" in module_name or "\\" in module_name:
            path = Path(module_name)
            if not path.is_file():
                raise ShapesilError(f"--robot-driver {spec!r}: {path}: no such file")
            name = f"shapesil_driver_{path.stem}"
            mod_spec = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(mod_spec)
            sys.modules[name] = module
            mod_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(module_name)
    except ShapesilError:
        raise
    except Exception as exc:
        raise ShapesilError(f"--robot-driver {spec!r}: cannot import {module_name} ({type(exc).__name__}: {exc})") from None
    cls = getattr(module, class_name, None)
    if cls is None:
        raise ShapesilError(f"--robot-driver {spec!r}: {module_name} has no {class_name}")
    return _checked(cls, spec)


def _checked(cls, spec):
    needed = ("connect", "current_pose", "move_to", "stop", "close")
    missing = [m for m in needed if not callable(getattr(cls, m, None))]
    if not isinstance(cls, type) or missing:
        raise ShapesilError(f"--robot-driver {spec!r}: not a robot driver class (missing {', '.join(missing) or 'a class'}; "
                            "see stages/robot/driver.py)")
    return cls


def make_driver(spec, address, options, settings):
    """An instance of the driver ``spec`` (see load_driver_class)."""
    cls = load_driver_class(spec)
    try:
        return cls(address, options, settings)
    except ShapesilError:
        raise
    except Exception as exc:
        raise ShapesilError(f"--robot-driver {spec!r}: {cls.__name__}({address!r}, ...) failed "
                            f"({type(exc).__name__}: {exc})") from None
