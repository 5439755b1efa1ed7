"""The robot: a KUKA controller reached through an OPC server (OpenOPC Gateway) or KukaVarProxy.

On the robot interpreter runs the KRL program we ship
(``stages/robot/krl/shapesil_server.src`` / ``.dat``). The handshake has no flag
that both sides write: the client writes the target and then a new request
number ``SHAPESIL_REQ = n``; the program, idle while ``SHAPESIL_ACK`` equals
``SHAPESIL_REQ``, takes ``n``, checks the target with INVERSE, moves PTP, stops
the advance run, sets ``SHAPESIL_STATE`` (2 arrived, -1 refused) and last
``SHAPESIL_ACK = n``. Only the client writes REQ, only the program writes ACK,
so a request written while an older move still runs is never erased; before
every command the client waits until the program is idle (ACK = REQ), and on
(re)start the program sets ACK = REQ so a stale request never moves the arm.

Two ways to the variables, the same program:

* ``opc://HOST[:PORT]`` (or ``HOST[:PORT]``): the unmodified ``OpenOPC`` module
  (OpenOPC-Python3x) through the OpenOPC Gateway Service (Pyro4, port 7766):
  ``OpenOPC.open_client`` then ``connect``, ``read``, ``write``, ``servers``,
  ``close``. Values are sent as plain ``float``/``int``/``bool`` (Pyro's serpent
  rejects numpy types).
* ``kvp://HOST[:PORT]``: KukaVarProxy (TCP, port 7000) through the unmodified
  ``py_openshowvar.openshowvar`` client (``read``/``write`` with ``debug=False``,
  ``close``). Its habits and how they are met: its constructor connects without a
  timeout and swallows a failure, so the address is probed first with a timeout
  and the library's socket (``.sock``) is given one; it reads each reply with one
  ``recv(256)`` and returns ``None`` for a failure *and* for a reply out of step,
  so the raw reply (``.rsp``) and message id (``.msg_id``) tell the two apart and
  a connection out of step is reopened (reads and writes are idempotent here, so
  one retry is safe); it has no reconnect, so a connection KukaVarProxy dropped
  (idle for 30 s, or more than 10 clients) is reopened once; values come back
  as bytes. An empty value with the success status means "no such variable".

Values are accepted typed or as KRL/CrossComm text everywhere (``krl_values``):
TRUE/FALSE, numbers as text (exponents too), quoted strings, ``#ENUM``,
``{E6POS: ...}``. Poses are KUKA E6POS: X, Y, Z in mm, A, B, C in degrees,
``R = Rz(A) Ry(B) Rx(C)``. OpenOPC, Pyro4 and py-openshowvar are imported only
here, when a robot is used.
"""

from __future__ import annotations

import contextlib
import logging
import re
import socket
import struct
import time
from dataclasses import dataclass, field

import numpy as np

from stages.errors import ShapesilError
from stages.geometry.poses import MM_PER_UNIT, e6pos_to_matrix, format_e6pos, matrix_to_e6pos, mm_per_unit
from stages.robot import krl_values
from stages.robot.driver import (
    ControllerError,
    FlangePose,
    MotionSettings,
    MoveNotReached,
    MoveRefused,
    MoveResult,
    RobotConnectionError,
    RobotDriver,
    RobotError,
    check_arrival,
    pose_error,
)

__all__ = [
    "DEFAULT_PORT", "KVP_PORT", "DEFAULT_ITEMS", "ROLE_TYPES", "RobotConfig", "KukaRobot", "parse_items",
    "parse_robot_address", "mm_per_unit", "MM_PER_UNIT", "pose_error", "RobotError", "RobotConnectionError",
    "MoveRefused", "MoveNotReached", "ControllerError",
]

log = logging.getLogger("shapesil")

DEFAULT_PORT = 7766      # OpenOPC Gateway Service
KVP_PORT = 7000          # KukaVarProxy

# role -> variable name; the defaults match stages/robot/krl/shapesil_server.dat
DEFAULT_ITEMS = {
    "request": "SHAPESIL_REQ",      # INT: only the client writes it, last, after the target
    "ack": "SHAPESIL_ACK",          # INT: only the program writes it, last, after the outcome
    "x": "SHAPESIL_X",              # REAL, mm
    "y": "SHAPESIL_Y",
    "z": "SHAPESIL_Z",
    "a": "SHAPESIL_A",              # REAL, deg
    "b": "SHAPESIL_B",
    "c": "SHAPESIL_C",
    "speed": "SHAPESIL_VEL",        # REAL, percent of the axes' maximum speed for the PTP
    "state": "SHAPESIL_STATE",      # INT: 0 idle, 1 moving, 2 arrived, -1 refused (INVERSE failed)
    "seq": "SHAPESIL_SEQ",          # INT: moves completed since the program started
    "pos_act": "$POS_ACT",          # E6POS of the flange (the program runs with $TOOL = $NULLFRAME)
    "pro_state": "$PRO_STATE1",     # robot interpreter state: #P_ACTIVE while the program runs
    "pro_name": "$PRO_NAME1[]",     # name of the selected robot program
    "mode": "$MODE_OP",             # operating mode: #T1, #T2, #AUT, #EX
    "stopmess": "$STOPMESS",        # TRUE while a stop message is pending
    "override": "$OV_PRO",          # program override, percent
}
# role -> the KRL type the client reads it as (the .dat declares the program's; a test compares them)
ROLE_TYPES = {
    "request": "INT", "ack": "INT", "x": "REAL", "y": "REAL", "z": "REAL", "a": "REAL", "b": "REAL", "c": "REAL",
    "speed": "REAL", "state": "INT", "seq": "INT", "pos_act": "E6POS", "pro_state": "ENUM", "pro_name": "STRING",
    "mode": "ENUM", "stopmess": "BOOL", "override": "INT",
}
TARGET_ROLES = ("x", "y", "z", "a", "b", "c")
STATE_IDLE, STATE_MOVING, STATE_ARRIVED, STATE_REFUSED = 0, 1, 2, -1
REQ_MAX = 2**31 - 1              # KRL INT is 32-bit signed; the request number wraps to 1
DEFAULT_PROGRAM = "SHAPESIL_SERVER"
DEFAULT_MODES = ("AUT", "EX")
RENAMED_ROLES = {"command": "the handshake has no command flag any more: use request=NAME and ack=NAME"}


@dataclass
class RobotConfig:
    host: str = "localhost"
    port: int | None = None            # None: 7766 for opc, 7000 for kvp
    protocol: str = "opc"              # "opc" (OpenOPC gateway) or "kvp" (KukaVarProxy)
    opc_server: str | None = None      # None: the one servers() lists whose name mentions KUKA or KRC
    opc_host: str = "localhost"        # where the OPC server runs, as seen from the gateway
    items: dict = field(default_factory=lambda: dict(DEFAULT_ITEMS))
    program: str | None = DEFAULT_PROGRAM   # None: do not check the program's name
    allowed_modes: tuple = DEFAULT_MODES
    motion: MotionSettings = field(default_factory=MotionSettings)   # speed, timeouts, arrival tolerances

    def __post_init__(self):
        if self.protocol not in ("opc", "kvp"):
            raise ShapesilError(f"robot: unknown protocol {self.protocol!r} (opc or kvp)")
        if self.port is None:
            self.port = DEFAULT_PORT if self.protocol == "opc" else KVP_PORT

    @property
    def address(self):
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"

    @property
    def settings(self):
        return self.motion

    def to_dict(self):
        d = {"driver": "kuka", "protocol": self.protocol, "address": f"{self.protocol}://{self.address}",
             "items": dict(self.items), "program": self.program, "allowed_modes": list(self.allowed_modes),
             "speed_percent": self.motion.speed_percent, "move_timeout_s": self.motion.move_timeout_s,
             "position_tol_mm": self.motion.position_tol_mm, "angle_tol_deg": self.motion.angle_tol_deg}
        if self.protocol == "opc":
            d.update(gateway=self.address, opc_server=self.opc_server, opc_host=self.opc_host)
        else:
            d.update(kukavarproxy=self.address)
        return d


def parse_robot_address(text):
    """(protocol, host, port or None) from ``HOST``, ``HOST:PORT``, ``opc://HOST[:PORT]``, ``kvp://HOST[:PORT]``.

    IPv6 addresses go in brackets: ``kvp://[fe80::1]:7000``."""
    value = str(text).strip()
    protocol = "opc"
    m = re.match(r"^([A-Za-z][A-Za-z0-9+.-]*)://(.*)$", value)
    if m:
        protocol, value = m.group(1).lower(), m.group(2).rstrip("/")
        if protocol not in ("opc", "kvp"):
            raise ShapesilError(f"--robot {text!r}: unknown scheme {protocol}:// (opc:// for an OpenOPC gateway, "
                                "kvp:// for KukaVarProxy; another arm: --robot-driver)")
    m = re.fullmatch(r"\[([^\]]+)\](?::(\d+))?", value) or re.fullmatch(r"([^:\[\]]+)(?::(\d+))?", value)
    if not m or not m.group(1):
        raise ShapesilError(f"--robot {text!r}: expected HOST, HOST:PORT, opc://HOST[:PORT] or kvp://HOST[:PORT]")
    port = int(m.group(2)) if m.group(2) else None
    if port is not None and not 0 < port < 65536:
        raise ShapesilError(f"--robot {text!r}: port {port} is not within 1..65535")
    return protocol, m.group(1), port


def parse_items(pairs, base=None):
    """Item overrides from ``ROLE=NAME`` strings; unknown roles are an error."""
    items = dict(base or DEFAULT_ITEMS)
    for p in pairs or ():
        role, sep, name = str(p).partition("=")
        role = role.strip().lower()
        if not sep or not name.strip():
            raise ShapesilError(f"--robot-item {p!r}: expected ROLE=NAME, e.g. request=MY_REQ")
        if role in RENAMED_ROLES:
            raise ShapesilError(f"--robot-item {p!r}: {RENAMED_ROLES[role]}")
        if role not in DEFAULT_ITEMS:
            raise ShapesilError(f"--robot-item {p!r}: unknown role {role!r} (roles: {', '.join(DEFAULT_ITEMS)})")
        items[role] = name.strip()
    return items


def _register_opc_exceptions(Pyro4, OpenOPC):
    """Let OpenOPC's own exceptions raised on the gateway arrive as themselves, not as SerializeError."""
    def make(cls):
        return lambda classname, data: cls(*data.get("args", ()))

    for name in ("OPCError", "TimeoutError"):
        cls = getattr(OpenOPC, name, None)
        if cls is not None:
            Pyro4.util.SerializerBase.register_dict_to_class(f"OpenOPC.{name}", make(cls))


def _short(exc):
    text = str(exc).strip().splitlines()
    return text[-1] if text else type(exc).__name__


MISSING = object()   # a variable the server says does not exist


# --- the OpenOPC gateway -----------------------------------------------------------------

class OpcTransport:
    """Variables through the OpenOPC Gateway Service (Pyro4) and the OPC server behind it."""

    kind = "opc"

    def __init__(self, cfg):
        self.cfg = cfg
        self.opc = None
        self._Pyro4 = None
        self.server_name = None

    @property
    def where(self):
        return f"the OpenOPC gateway at {self.cfg.address}"

    def connect(self):
        try:
            import OpenOPC
            import Pyro4
        except ImportError as exc:  # pragma: no cover - dependency is declared
            raise RobotError(f"robot: cannot import the OpenOPC client ({exc}); install OpenOPC-Python3x") from None
        self._Pyro4 = Pyro4
        _register_opc_exceptions(Pyro4, OpenOPC)
        old_timeout = Pyro4.config.COMMTIMEOUT
        Pyro4.config.COMMTIMEOUT = float(self.cfg.motion.comm_timeout_s)
        try:
            self.opc = OpenOPC.open_client(self.cfg.host, int(self.cfg.port))
            self.opc._pyroTimeout = float(self.cfg.motion.comm_timeout_s)
        except Pyro4.errors.NamingError as exc:
            raise RobotConnectionError(f"robot: {self.cfg.address} answers but is not an OpenOPC gateway ({exc})") from None
        except Pyro4.errors.CommunicationError as exc:
            if "unknown object" in str(exc):
                raise RobotConnectionError(f"robot: {self.cfg.address} is a Pyro server but not an OpenOPC gateway "
                                           "(it has no object 'opc')") from None
            raise RobotConnectionError(
                f"robot: cannot reach the OpenOPC gateway at {self.cfg.address} ({_short(exc)}); is the OpenOPC "
                "Gateway Service running on the controller and the port open? (KukaVarProxy: --robot kvp://HOST)") from None
        except OSError as exc:
            raise RobotConnectionError(f"robot: cannot reach the OpenOPC gateway at {self.cfg.address} ({exc})") from None
        finally:
            Pyro4.config.COMMTIMEOUT = old_timeout
        server = self.cfg.opc_server or self._pick_server()
        self._call(lambda: self.opc.connect(server, self.cfg.opc_host), f"connecting to OPC server {server!r}")
        self.server_name = server
        return server

    def _pick_server(self):
        servers = [str(s) for s in (self._call(lambda: self.opc.servers(self.cfg.opc_host), "listing OPC servers") or [])]
        kuka = [s for s in servers if "kuka" in s.lower() or "krc" in s.lower()]
        if len(kuka) == 1:
            return kuka[0]
        if len(servers) == 1:
            return servers[0]
        listed = ", ".join(servers) if servers else "none"
        raise RobotError(f"robot: cannot tell which OPC server is the robot's (servers on {self.cfg.address}: {listed}); "
                         "name it with --opc-server")

    def _call(self, fn, what):
        if self.opc is None:
            raise RobotConnectionError(f"robot: not connected to {self.where}")
        Pyro4 = self._Pyro4
        try:
            return fn()
        except Pyro4.errors.TimeoutError:
            raise RobotConnectionError(f"robot: {self.where} did not answer within {self.cfg.motion.comm_timeout_s:g} s while "
                                       f"{what}") from None
        except Pyro4.errors.CommunicationError as exc:
            raise RobotConnectionError(f"robot: lost the connection to {self.where} while {what} ({_short(exc)})") from None
        except Pyro4.errors.PyroError as exc:
            raise RobotError(f"robot: {self.where} failed while {what} ({_short(exc)})") from None
        except Exception as exc:
            if type(exc).__module__ == "OpenOPC":
                raise RobotError(f"robot: OPC error while {what}: {exc}") from None
            raise

    def read(self, names):
        """Values of ``names`` in order; MISSING for an item the server does not have."""
        rows = self._call(lambda: self.opc.read(list(names)), f"reading {', '.join(names)}")
        if not isinstance(rows, (list, tuple)) or len(rows) != len(names):
            raise RobotError(f"robot: unexpected answer to read({list(names)}): {rows!r}")
        out = []
        for name, row in zip(names, rows):
            value, quality = row[1], row[2]
            if quality != "Good":
                if value is None:
                    out.append(MISSING)
                    continue
                raise RobotError(f"robot: reading {name} gave quality {quality!r}")
            out.append(value)
        return out

    def write(self, pairs):
        """Write [(name, (typed value, kind))] in one call; any non-Success is an error."""
        plain = [(n, _plain(v)) for n, (v, _) in pairs]
        res = self._call(lambda: self.opc.write(plain), f"writing {', '.join(p[0] for p in plain)}")
        if len(plain) == 1 and isinstance(res, str):
            res = [(plain[0][0], res)]
        bad = [f"{r[0]} ({r[1]})" for r in res if r[1] != "Success"]
        if bad:
            raise RobotError(f"robot: writing {', '.join(bad)} failed; is the variable declared GLOBAL in the .dat file?")

    def close(self):
        if self.opc is None:
            return
        opc, self.opc = self.opc, None
        with contextlib.suppress(Exception):
            opc.close()
        with contextlib.suppress(Exception):
            opc._pyroRelease()


def _plain(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    return str(v)


# --- KukaVarProxy ------------------------------------------------------------------------------

FAILURE_TAIL = b"\x00\x01\x00"   # KukaVarProxy's status bytes for a failed read or write
PY_OPENSHOWVAR_RECV = 256         # py-openshowvar reads each reply with one recv(256)


class KvpTransport:
    """Variables through KukaVarProxy with the unmodified py-openshowvar client (see the module docstring)."""

    kind = "kvp"

    def __init__(self, cfg):
        self.cfg = cfg
        self.client = None
        self.server_name = None
        self.reconnects = 0

    @property
    def where(self):
        return f"KukaVarProxy at {self.cfg.address}"

    def connect(self):
        self._open()
        self.server_name = f"KukaVarProxy {self.cfg.address}"
        return self.server_name

    def _open(self):
        try:
            from py_openshowvar import openshowvar
        except ImportError as exc:  # pragma: no cover - dependency is declared
            raise RobotError(f"robot: cannot import py-openshowvar ({exc}); install py-openshowvar") from None
        t = float(self.cfg.motion.comm_timeout_s)
        # openshowvar() connects without a timeout and ignores a failure: find out first, with one
        try:
            socket.create_connection((self.cfg.host, int(self.cfg.port)), timeout=t).close()
        except (socket.timeout, TimeoutError):
            raise RobotConnectionError(f"robot: cannot reach {self.where} (no answer within {t:g} s); is the "
                                       "controller on the network and the port open?") from None
        except OSError as exc:
            raise RobotConnectionError(
                f"robot: cannot reach {self.where} ({exc.strerror or exc}); is KukaVarProxy running on the controller "
                f"and port {self.cfg.port} open? (an OpenOPC gateway: --robot opc://HOST)") from None
        client = openshowvar(self.cfg.host, int(self.cfg.port))
        try:
            client.sock.getpeername()
        except OSError as exc:
            with contextlib.suppress(Exception):
                client.close()
            raise RobotConnectionError(f"robot: cannot reach {self.where} ({exc.strerror or exc})") from None
        client.sock.settimeout(t)
        self.client = client

    def _drop(self):
        client, self.client = self.client, None
        if client is not None:
            with contextlib.suppress(Exception):
                client.close()

    def _request(self, call, what):
        """Run ``call(client)`` (a py-openshowvar read or write); the value's bytes, or None for a failure status."""
        problem = None
        for attempt in range(2):
            if self.client is None:
                if attempt:
                    self.reconnects += 1
                    try:
                        self._open()
                    except RobotConnectionError as exc:
                        again = str(exc).removeprefix("robot: ")
                        raise RobotConnectionError(f"robot: lost the connection to {self.where} while {what} "
                                                   f"({problem}), and {again}") from None
                else:
                    self._open()
            client = self.client
            try:
                value = call(client)
            except (socket.timeout, TimeoutError):
                self._drop()
                raise RobotConnectionError(f"robot: {self.where} did not answer within {self.cfg.motion.comm_timeout_s:g} s "
                                           f"while {what}") from None
            except (OSError, struct.error) as exc:
                rsp = getattr(client, "rsp", None)
                closed = (isinstance(exc, struct.error) and not rsp) or isinstance(
                    exc, (ConnectionResetError, ConnectionAbortedError, BrokenPipeError))
                problem = ("the connection was closed" if closed
                           else _short(exc) if isinstance(exc, OSError) else f"a short answer of {len(rsp)} bytes")
                self._drop()
                continue
            if value is not None:
                return value
            rsp = client.rsp or b""
            if rsp[-3:] == FAILURE_TAIL and rsp[:2] == struct.pack("!H", client.msg_id):
                return None
            if len(rsp) >= PY_OPENSHOWVAR_RECV:
                self._drop()
                raise RobotError(f"robot: {self.where}: the answer while {what} is longer than the "
                                 f"{PY_OPENSHOWVAR_RECV} bytes py-openshowvar reads at once (a limit of that client); "
                                 "read a shorter variable")
            problem = "an answer out of step (split, or to an earlier request)"
            self._drop()   # what is left in the socket belongs to no request of ours: start clean
        raise RobotConnectionError(f"robot: lost the connection to {self.where} while {what} ({problem}); "
                                   "KukaVarProxy drops clients idle for 30 s and serves at most 10")

    def read(self, names):
        out = []
        for name in names:
            value = self._request(lambda c: c.read(name, debug=False), f"reading {name}")
            if value is None:
                raise RobotError(f"robot: {self.where} could not read {name} (failure status: is it connected to the "
                                 "controller's cross interface?)")
            out.append(MISSING if value == b"" else krl_values.text(value))
        return out

    def write(self, pairs):
        for name, (value, kind) in pairs:
            lit = krl_values.literal(value, kind)
            res = self._request(lambda c: c.write(name, lit, debug=False), f"writing {name}")
            if res is None:
                raise RobotError(f"robot: {self.where} refused {name} = {lit} (failure status); is the variable "
                                 "declared GLOBAL in the .dat file, with that type?")

    def close(self):
        self._drop()


# --- the KUKA driver -----------------------------------------------------------------------------

class KukaRobot(RobotDriver):
    """A KUKA arm commanded through the shapesil KRL program, over OPC or KukaVarProxy.

    Use as a context manager: ``with KukaRobot(cfg) as robot: robot.move_to(fields)``.
    """

    name = "kuka"

    def __init__(self, config: RobotConfig):
        super().__init__(f"{config.protocol}://{config.address}", {}, config.settings)
        self.cfg = config
        self.items = dict(config.items)
        self.transport = OpcTransport(config) if config.protocol == "opc" else KvpTransport(config)
        self.server_name = None
        self.pending = None          # (request number, label) of a request not yet acknowledged
        self.connected = False

    @property
    def where(self):
        return self.transport.where

    # --- connection ------------------------------------------------------------
    def connect(self):
        try:
            self.server_name = self.transport.connect()
            self._check_items()
        except BaseException:
            self.transport.close()
            raise
        self.connected = True
        log.info("robot: connected to %s via %s", self.server_name, self.where)
        return self

    def _check_items(self):
        names = list(dict.fromkeys(self.items.values()))
        values = self.transport.read(names)
        missing = [n for n, v in zip(names, values) if v is MISSING]
        if missing:
            where = f"the OPC server {self.server_name!r}" if self.transport.kind == "opc" else self.where
            raise RobotError(
                f"robot: {where} has no readable item(s) {', '.join(missing)}; is the shapesil_server KRL program "
                "(.dat) loaded, or do the names differ (--robot-item ROLE=NAME)?")

    def close(self):
        self.connected = False
        self.transport.close()

    def describe(self):
        return self.cfg.to_dict()

    # --- values ----------------------------------------------------------------
    def read(self, roles):
        """{role: value} for ``roles``, each read as its KRL type whether the server sends it typed or as text."""
        names = [self.items[r] for r in roles]
        values = self.transport.read(names)
        out = {}
        for role, name, value in zip(roles, names, values):
            if value is MISSING:
                raise RobotError(f"robot: {self.where} has no variable {name}")
            try:
                out[role] = krl_values.read_as(ROLE_TYPES[role], value)
            except ValueError as exc:
                raise RobotError(f"robot: {name} = {value!r} is not a KRL {ROLE_TYPES[role]} ({exc})") from None
        return out

    def write(self, role_values):
        """Write {role: value}: typed over OPC, as KRL literals over KukaVarProxy."""
        self.transport.write([(self.items[r], (v, ROLE_TYPES[r])) for r, v in role_values.items()])

    # --- state ----------------------------------------------------------------
    def current_pose(self):
        """FlangePose of $POS_ACT (its raw text kept)."""
        raw = self.transport.read([self.items["pos_act"]])[0]
        return self._pose(raw)

    def _pose(self, raw):
        if raw is MISSING:
            raise RobotError(f"robot: {self.where} has no variable {self.items['pos_act']}")
        try:
            fields = krl_values.as_e6pos(raw)
        except ValueError as exc:
            raise RobotError(f"robot: cannot read {self.items['pos_act']} ({exc})") from None
        return FlangePose(e6pos_to_matrix(fields), krl_values.text(raw).strip())

    def check_ready(self):
        """Raise ControllerError unless the program runs, the mode allows motion and nothing blocks it."""
        roles = ["pro_state", "mode", "stopmess", "override"] + (["pro_name"] if self.cfg.program else [])
        st = self.read(roles)
        state = st["pro_state"]
        if self.cfg.program and st["pro_name"].upper() != self.cfg.program.upper():
            raise ControllerError(f"robot: the selected program is {st['pro_name']!r}, not {self.cfg.program}; select "
                                  f"{self.cfg.program.lower()}.src on the teach pendant and start it")
        if state != "P_ACTIVE":
            hint = {"P_RESET": "selected but not started", "P_STOP": "stopped", "P_END": "ended",
                    "P_FREE": "not selected"}.get(state, "not running")
            raise ControllerError(f"robot: the KRL program is {hint} ({self.items['pro_state']} = #{state}); "
                                  "start it on the teach pendant")
        if st["mode"] not in {krl_values.as_enum(m) for m in self.cfg.allowed_modes}:
            raise ControllerError(f"robot: operating mode #{st['mode']} does not allow this capture (allowed: "
                                  f"{', '.join('#' + krl_values.as_enum(m) for m in self.cfg.allowed_modes)}; see --allow-mode)")
        if st["stopmess"]:
            raise ControllerError(f"robot: a stop message is pending ({self.items['stopmess']} = TRUE); acknowledge "
                                  "it on the teach pendant")
        if st["override"] <= 0:
            raise ControllerError(f"robot: the program override is {st['override']:g} % ({self.items['override']}); "
                                  "the robot would not move")
        return st

    def handshake(self):
        """(SHAPESIL_REQ, SHAPESIL_ACK) now; the program is idle when they are equal."""
        st = self.read(["request", "ack"])
        return st["request"], st["ack"]

    def wait_idle(self, timeout_s):
        """Wait until the program has acknowledged the last request (ACK = REQ); True if it has.

        A lost connection is raised (RobotConnectionError), not taken for "busy"."""
        deadline = time.monotonic() + timeout_s
        said = False
        while True:
            req, ack = self.handshake()
            if req == ack:
                if self.pending and self.pending[0] == ack:
                    self.pending = None
                return True
            if not said:
                log.info("robot: waiting for the KRL program to finish request %d (%s = %d)", req,
                         self.items["ack"], ack)
                said = True
            if time.monotonic() > deadline:
                return False
            time.sleep(self.cfg.motion.poll_interval_s)

    def resume_note(self):
        return (f"waits until the KRL program has finished whatever it was given ({self.items['ack']} = "
                f"{self.items['request']})")

    # --- motion ---------------------------------------------------------------
    def move_to(self, target, label="target"):
        """Command a PTP move and confirm arrival; returns a MoveResult.

        ``target`` is base_from_flange (4, 4, mm) or E6POS fields {X..C} (mm, deg).
        Raises MoveRefused (the program's INVERSE check failed), MoveNotReached
        (not acknowledged within the timeout, or reached short), ControllerError
        (the program stopped, or another client commands it) or
        RobotConnectionError. Nothing is written on an error: there is no flag to
        clear, and a request the program has taken runs to its end.
        """
        if isinstance(target, dict):
            fields = {k: float(target[k]) for k in "XYZABC"}
        else:
            fields = matrix_to_e6pos(np.asarray(target, float))
        T = e6pos_to_matrix(fields)
        self.check_ready()
        req, ack = self.handshake()
        if req != ack:
            if not self.wait_idle(self.cfg.motion.move_timeout_s):
                raise ControllerError(
                    f"robot: the KRL program has not finished request {req} ({self.items['request']} = {req}, "
                    f"{self.items['ack']} = {ack}) after {self.cfg.motion.move_timeout_s:g} s, before {label}: is the arm "
                    "stalled, or is another client commanding it? Restart the program (it then drops the request)")
            req, ack = self.handshake()
        n = 1 if req >= REQ_MAX or req < 0 else req + 1
        self.write({**{r: fields[r.upper()] for r in TARGET_ROLES}, "speed": float(self.cfg.motion.speed_percent)})
        commanded_at = time.time()
        self.pending = (n, label)
        self.write({"request": n})
        st = self._await_ack(n, label, T)
        reached_at = time.time()
        self.pending = None
        state = st["state"]
        if state == STATE_REFUSED:
            raise MoveRefused(f"the controller refused {label} ({self.items['state']} = -1: INVERSE found no "
                              "solution within the axis limits)")
        reached = self.current_pose()       # at rest: the program acknowledges after WAIT SEC 0
        if state != STATE_ARRIVED:
            raise MoveNotReached(f"robot: request {n} for {label} was acknowledged with {self.items['state']} = {state}, "
                                 f"not {STATE_ARRIVED} (arrived): the program was restarted before it finished")
        seq = self.read(["seq"])["seq"]
        commanded = FlangePose(T, format_e6pos(fields, digits=6))
        result = MoveResult(commanded, reached, commanded_at, reached_at, {"request": n, "seq": seq})
        check_arrival(result, self.cfg.settings, label, f"{self.items['pos_act']}")
        return result

    def _await_ack(self, n, label, T):
        deadline = time.monotonic() + self.cfg.motion.move_timeout_s
        roles = ["ack", "request", "pro_state", "stopmess"]
        while True:
            st = self.read(roles)
            if st["ack"] == n:
                return {**st, **self.read(["state"])}   # read after ACK: the program set it before
            if st["request"] != n:
                self.pending = None
                raise ControllerError(f"robot: {self.items['request']} changed to {st['request']} while the program was "
                                      f"moving to {label} (request {n}): another client is commanding the robot")
            if st["pro_state"] != "P_ACTIVE" or st["stopmess"]:
                self.pending = None      # a stopped program does not move; restarting it drops the request
                st.update(self.read(["pro_state", "stopmess"]))   # again: over KukaVarProxy reads are one by one
                raw = self.current_pose().text
                raise ControllerError(
                    f"robot: the controller stopped the program while moving to {label} ({self.items['pro_state']} = "
                    f"#{st['pro_state']}, {self.items['stopmess']} = {'TRUE' if st['stopmess'] else 'FALSE'}; last "
                    f"{self.items['pos_act']} {raw}); acknowledge the message on the teach pendant, restart the "
                    "program, then --resume")
            if time.monotonic() > deadline:
                pose = self.current_pose()
                dist, ang = pose_error(pose.base_from_flange, T)
                state = self.read(["state"])["state"]
                raise MoveNotReached(
                    f"robot did not reach {label} within {self.cfg.motion.move_timeout_s:g} s (still {dist:.1f} mm and "
                    f"{ang:.1f} deg away, {self.items['state']} = {state}, request {n} not acknowledged)", busy=True)
            time.sleep(self.cfg.motion.poll_interval_s)

    def stop(self):
        """What the arm may still do; writes nothing (the program finishes a PTP it has taken)."""
        if self.pending is None:
            return ""
        n, label = self.pending
        return (f"the arm may still be finishing its move to {label} (request {n}): the KRL program completes a PTP "
                "it has started (use the controller's own stop if it must not)")
