"""Simulated hardware that speaks the real protocols, for rehearsing and testing ``capture``.

* ``SimController`` (``krl_controller``) — a KUKA controller running the shipped
  KRL program, its variables parsed from ``shapesil_server.dat`` and its logic
  modelled on ``shapesil_server.src``: ``$POS_ACT``, the interpreter state and
  mode, PTP motion with a realistic duration, the program's INVERSE check (a
  reach sphere around the shoulder and a minimum height), and injectable faults
  (refuse, stall, slow, stop short, controller stop, dropped connection).
* ``SimGateway`` — a Pyro4 daemon with the OpenOPC Gateway Service's interface:
  object ``opc`` with ``create_client`` / ``release_client`` / ``get_clients``,
  returning client proxies whose ``connect``, ``read``, ``write``, ``list``,
  ``properties``, ``info``, ``servers``, ``ping``, ``close`` return what the real
  gateway's ``OpenOPC.client`` returns. The unmodified ``OpenOPC.open_client``
  talks to it. ``values="strings"`` makes its OPC server relay every value as
  KRL text, as KUKA's own servers do.
* ``SimKukaVarProxy`` (``kvp_server``) — KukaVarProxy's TCP byte protocol (port
  7000); the unmodified ``py_openshowvar`` client talks to it.
* ``SimCamera`` — an HTTP server with the Axis VAPIX still-image endpoint
  ``/axis-cgi/jpg/image.cgi?resolution=WxH`` behind Digest (or Basic) auth, which
  renders the scene from the simulated robot's current flange pose through a
  hand-eye transform and intrinsics, with injectable 401/5xx/slow/truncated/
  non-JPEG answers.

Everything binds to 127.0.0.1 by default; port 0 picks a free port. The robot
works in mm (E6POS); the scene, hand-eye and camera poses in the scene's unit.
Nothing here imports the robot client (``stages.robot``): the simulation is an
independent oracle of it (``tests/test_architecture.py`` holds that).
"""

from __future__ import annotations

import base64
import contextlib
import datetime
import hashlib
import ipaddress
import logging
import math
import random
import re
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np

from stages.errors import ShapesilError
from stages.geometry.poses import check_rigid, invert, make_transform, mm_per_unit, rot_x, rot_z
from stages.sim.krl_controller import SimController, SimWorkspace, pop_fault
from stages.sim.kvp_server import SimKukaVarProxy

__all__ = ["SimController", "SimWorkspace", "SimGateway", "SimKukaVarProxy", "SimCamera", "SimHardware",
           "example_scene", "run_sim_hardware", "pop_fault", "SERVER_NAME", "VAPIX_PATH", "is_loopback"]

log = logging.getLogger("shapesil")

SERVER_NAME = "Shapesil.SimKRC.1"
VAPIX_PATH = "/axis-cgi/jpg/image.cgi"
PORTS = {"opc": 7766, "kvp": 7000}


def is_loopback(host):
    """True if ``host`` is a loopback address or ``localhost`` (nothing outside this machine reaches it)."""
    if str(host).strip().lower() in ("localhost", "localhost.localdomain"):
        return True
    try:
        return ipaddress.ip_address(str(host).strip("[]")).is_loopback
    except ValueError:
        return False


def default_flange_from_camera(mm_per_unit_=1.0):
    """A plausible eye-in-hand mount: 40 mm off the flange axis, 80 mm out, turned 90 deg, tilted 2 deg."""
    R = rot_z(math.radians(90.0)) @ rot_x(math.radians(2.0))
    return make_transform(R, np.array([40.0, 0.0, 80.0]) / mm_per_unit_)


# --- the OpenOPC gateway --------------------------------------------------------------

def _opc_time():
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f+00:00")


def _vt(kind, values):
    if values == "strings":
        return "VT_BSTR"
    return {"BOOL": "VT_BOOL", "INT": "VT_I4", "REAL": "VT_R8"}.get(kind, "VT_BSTR")


def _wild(pattern):
    return re.compile("^" + re.escape(pattern).replace(r"\*", ".*").replace(r"\?", ".") + "$", re.IGNORECASE)


class SimGateway:
    """The OpenOPC Gateway Service on a Pyro4 daemon (object id ``opc``), in front of a SimController.

    ``values``: "typed" (the OPC server converts: BOOL, INT, REAL as such, CHAR
    arrays as plain text, ENUMs and structures as KRL text) or "strings" (every
    value as CrossComm's text, ``real_style`` "plain" or "exponent"). ``aliases``
    maps an OPC item name to the KRL variable it serves (a server that names
    items differently).
    """

    def __init__(self, controller, host="127.0.0.1", port=0, values="typed", real_style="plain", aliases=None):
        if values not in ("typed", "strings"):
            raise ValueError(f"values must be typed or strings, not {values!r}")
        self.controller = controller
        self.host = host
        self.port = int(port)
        self.values, self.real_style = values, real_style
        self.aliases = {k.upper(): v.upper() for k, v in (aliases or {}).items()}
        self.daemon = None
        self._thread = None
        self.clients = {}            # guid -> client object
        self.calls = []              # (method, args) log, for tests
        controller.on_drop = self.drop
        self._lock = threading.Lock()
        self.dropped = False

    @property
    def address(self):
        return f"{self.host}:{self.port}"

    def start(self):
        import Pyro4

        gateway = self

        @Pyro4.expose
        class opc:  # noqa: N801 - the gateway's object name and class, as OpenOPCService.py has them
            def __init__(self):
                self._remote_hosts, self._init_times, self._tx_times = {}, {}, {}

            def create_client(self):
                """Create a new OpenOPC instance in the Pyro server"""
                obj = _make_client(gateway, self)
                uri = self._pyroDaemon.register(obj)
                guid = uri.asString()
                obj._open_guid = guid
                self._remote_hosts[guid] = guid
                self._init_times[guid] = time.time()
                self._tx_times[guid] = time.time()
                gateway.clients[guid] = obj
                return Pyro4.Proxy(uri)

            def release_client(self, obj):
                """Release an OpenOPC instance in the Pyro server"""
                with contextlib.suppress(Exception):
                    self._pyroDaemon.unregister(obj)
                guid = obj.GUID()
                for d in (self._remote_hosts, self._init_times, self._tx_times):
                    d.pop(guid, None)
                gateway.clients.pop(guid, None)

            def get_clients(self):
                return [(k, self._remote_hosts.get(k), self._init_times.get(k), self._tx_times.get(k))
                        for k in list(self._init_times)]

        self.daemon = _TrackingDaemon(host=self.host, port=self.port)
        self.port = self.daemon.locationStr.rsplit(":", 1)[1]
        self.port = int(self.port)
        self.service = opc()
        self.daemon.register(self.service, objectId="opc")
        self.dropped = False
        self._thread = threading.Thread(target=self.daemon.requestLoop, name="sim-opc-gateway", daemon=True)
        self._thread.start()
        return self

    def stop(self):
        with self._lock:
            d, self.daemon = self.daemon, None
        if d is not None:
            d.shutdown()
            with contextlib.suppress(Exception):
                d.close()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def drop(self):
        """The network goes away: every connection and the listening socket close."""
        self.dropped = True
        d = self.daemon
        if d is not None:
            d.cut_connections()
        threading.Thread(target=self.stop, name="sim-opc-drop", daemon=True).start()

    def restart(self):
        """Bring the gateway back on the same port (clients must reconnect)."""
        self.stop()
        self.clients.clear()
        return self.start()

    def wait_ready(self, timeout_s=10.0):
        """Poll until the gateway answers a Pyro ping, with a deadline; raises on timeout."""
        import Pyro4

        deadline = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < deadline:
            try:
                with Pyro4.Proxy(f"PYRO:opc@{self.host}:{self.port}") as p:
                    p._pyroTimeout = 1.0
                    p._pyroBind()
                    return True
            except Pyro4.errors.CommunicationError as exc:
                last = exc
            time.sleep(0.02)
        raise ShapesilError(f"simulated OPC gateway at {self.address} not ready within {timeout_s:g} s ({last})")


def _tracking_daemon_class():
    import Pyro4

    class TrackingDaemon(Pyro4.Daemon):
        """A Pyro4 daemon that remembers its client connections so a test can cut them."""

        def __init__(self, *args, **kwargs):
            self._conns = set()
            self._conns_lock = threading.Lock()
            super().__init__(*args, **kwargs)

        def validateHandshake(self, conn, data):  # noqa: N802 - Pyro4 API
            with self._conns_lock:
                if self.refusing:
                    raise Pyro4.errors.CommunicationError("the network is down")
                self._conns.add(conn)
            return super().validateHandshake(conn, data)

        def clientDisconnect(self, conn):  # noqa: N802 - Pyro4 API
            with self._conns_lock:
                self._conns.discard(conn)

        refusing = False

        def cut_connections(self):
            with self._conns_lock:
                self.refusing = True
                conns, self._conns = list(self._conns), set()
            for c in conns:
                with contextlib.suppress(OSError):
                    c.sock.shutdown(socket.SHUT_RDWR)
                with contextlib.suppress(OSError):
                    c.close()

    return TrackingDaemon


def _TrackingDaemon(*args, **kwargs):  # noqa: N802 - builds the class lazily so Pyro4 loads only when used
    return _tracking_daemon_class()(*args, **kwargs)


def _make_client(gateway, service):
    """A gateway-side client object with OpenOPC.client's methods and return shapes."""
    import Pyro4

    ctrl = gateway.controller
    served = {v: k for k, v in gateway.aliases.items()}    # KRL name -> item name

    def krl_name(tag):
        """The KRL variable an item name serves, or None (a renamed variable is not served by its KRL name)."""
        t = (tag.decode() if isinstance(tag, bytes) else str(tag)).upper()
        if t in gateway.aliases:
            return gateway.aliases[t]
        return None if t in served else t

    @Pyro4.expose
    class client:  # noqa: N801 - OpenOPC's class name
        def __init__(self):
            self._open_guid = None
            self.opc_server = None
            self.opc_host = None
            self.opc_class = "Graybox.OPC.DAWrapper"
            self.client_name = None
            self._groups = {}

        def _opc_error(self, text):
            import OpenOPC

            return OpenOPC.OPCError(text)

        def _tx(self, method, *args):
            service._tx_times[self._open_guid] = time.time()
            gateway.calls.append((method, args))

        def GUID(self):
            return self._open_guid

        def servers(self, opc_host="localhost"):
            self._tx("servers", opc_host)
            return [SERVER_NAME]

        def connect(self, opc_server=None, opc_host="localhost"):
            self._tx("connect", opc_server, opc_host)
            if opc_server is None:
                opc_server = SERVER_NAME
            if SERVER_NAME not in opc_server.split(";"):
                raise self._opc_error(f"Connect: Cannot connect to any of the servers in the OPC_SERVER list ({opc_server})")
            self.opc_server, self.opc_host = SERVER_NAME, opc_host

        def _need_connection(self, what):
            if self.opc_server is None:
                raise self._opc_error(f"{what}: not connected to an OPC server (call connect() first)")

        def _read_one(self, tag):
            name = krl_name(tag)
            if name is None or ctrl.kind_of(name) is None:
                return None, "Error", None
            value = ctrl.text(name, gateway.real_style) if gateway.values == "strings" else ctrl.value(name)
            return value, "Good", _opc_time()

        def read(self, tags=None, group=None, size=None, pause=0, source="hybrid", update=-1, timeout=5000,
                 sync=False, include_error=False, rebuild=False):
            """Return list of (value, quality, time) tuples for the specified tag(s)"""
            self._tx("read", tags)
            self._need_connection("read")
            if isinstance(tags, (list, tuple)):
                single, names = False, list(tags)
            elif tags is None:
                single, names = False, []
            else:
                single, names = True, [tags]
            if any(not isinstance(t, (str, bytes)) for t in names):
                raise TypeError("read(): 'tags' parameter must be a string or a list of strings")
            if group is not None:
                self._groups[group] = 1
            out = []
            for t in names:
                value, quality, ts = self._read_one(t)
                if single:
                    out.append((value, quality, ts, "") if include_error else (value, quality, ts))
                else:
                    out.append((t, value, quality, ts, "") if include_error else (t, value, quality, ts))
            return out[0] if single else out

        def write(self, tag_value_pairs, size=None, pause=0, include_error=False):
            """Write list of (tag, value) pair(s) to the server"""
            self._tx("write", tag_value_pairs)
            self._need_connection("write")
            if not isinstance(tag_value_pairs, (list, tuple)) or not tag_value_pairs:
                raise TypeError("write(): 'tag_value_pairs' parameter must be a (tag, value) tuple or a list of (tag,value) tuples")
            single = isinstance(tag_value_pairs[0], (str, bytes))
            pairs = [tag_value_pairs] if single else list(tag_value_pairs)
            if any(not (isinstance(p, (list, tuple)) and len(p) >= 2 and isinstance(p[0], (str, bytes))) for p in pairs):
                raise TypeError("write(): 'tag_value_pairs' parameter must be a (tag, value) tuple or a list of (tag,value) tuples")
            out = []
            for tag, value in ((p[0], p[1]) for p in pairs):
                name = krl_name(tag)
                ok = name is not None and ctrl.write(name, value)
                status = "Success" if ok else "Error"
                msg = "" if ok else "The item is unknown or read-only, or the value has the wrong type"
                if single:
                    return (status, msg) if include_error else status
                out.append((tag, status, msg) if include_error else (tag, status))
            return out

        def list(self, paths="*", recursive=False, flat=False, include_type=False):
            """Return list of item nodes at specified path(s) (tree browser)"""
            self._tx("list", paths)
            self._need_connection("list")
            if isinstance(paths, (str, bytes)):
                paths = [paths]
            elif paths is None or len(paths) == 0:
                paths = ["*"]
            out = []
            for p in paths:
                rx = _wild(p)
                for name in (served.get(n, n) for n in ctrl.names()):
                    if rx.match(name) and name not in [o[0] if include_type else o for o in out]:
                        out.append((name, "Leaf") if include_type else name)
            return out

        def properties(self, tags, id=None):
            """Return list of property tuples (id, name, value) for the specified tag(s)"""
            self._tx("properties", tags)
            self._need_connection("properties")
            single_tag = not isinstance(tags, (list, tuple))
            names = [tags] if single_tag else list(tags)
            single = single_tag and id is not None and not isinstance(id, (list, tuple))
            out = []
            for t in names:
                value, quality, ts = self._read_one(t)
                name = krl_name(t)
                writable = name is not None and ctrl.writable(name)
                props = [(1, "Item Canonical DataType", _vt(name and ctrl.kind_of(name), gateway.values)),
                         (2, "Item Value", value),
                         (3, "Item Quality", quality), (4, "Item Timestamp", ts),
                         (5, "Item Access Rights", "Read/Write" if writable else "Read"),
                         (6, "Server Scan Rate", 100.0)]
                if id is not None:
                    ids = list(id) if isinstance(id, (list, tuple)) else [id]
                    vals = [dict((p[0], p[2]) for p in props).get(i) for i in ids]
                    if single:
                        return vals[0]
                    tag_props = [tuple(vals)] if not isinstance(id, (list, tuple)) else list(zip(ids, vals))
                else:
                    tag_props = [(0, "Item ID (virtual property)", t)] + props
                if not single_tag:
                    tag_props = [tuple([t] + list(p if isinstance(p, tuple) else (p,))) for p in tag_props]
                out.extend(tag_props)
            return out

        def info(self):
            """Return list of (name, value) pairs about the OPC server"""
            self._tx("info")
            return [("Protocol", "OpenOPC"), ("Gateway Host", gateway.address), ("Gateway Version", "1.2.0"),
                    ("Class", self.opc_class), ("Client Name", self.client_name or "OpenOPC"),
                    ("OPC Host", self.opc_host or ""), ("OPC Server", self.opc_server or ""), ("State", "Running"),
                    ("Version", "1.0 (Build 1)"), ("Browser", "Flat"), ("Start Time", _opc_time()),
                    ("Current Time", _opc_time()), ("Vendor", "shapesil simulated KUKA controller")]

        def ping(self):
            return self.opc_server is not None

        def groups(self):
            return list(self._groups)

        def remove(self, groups):
            for g in [groups] if isinstance(groups, (str, bytes)) else list(groups):
                self._groups.pop(g, None)

        def close(self, del_object=True):
            """Disconnect from the currently connected OPC server"""
            self._tx("close")
            self.opc_server = None
            self._groups = {}
            if del_object:
                service.release_client(self)

    return client()


# --- the network camera -------------------------------------------------------------

class SimCamera:
    """An Axis-like HTTP snapshot camera rendering the scene from the robot's current pose.

    ``flange_from_camera`` and ``world_from_base`` are (4, 4) in the scene's unit;
    ``camera`` is the native-resolution Camera. Requests for another resolution of
    the same aspect ratio get a scaled K; others get VAPIX's 400 error text.
    """

    def __init__(self, controller, solid, camera, flange_from_camera, world_from_base=None, units="mm",
                 render=None, host="127.0.0.1", port=0, user="root", password="pass", auth="digest",
                 realm="AXIS_SIMULATED", jpeg_quality=90, seed=0):
        if auth not in ("digest", "basic", "none"):
            raise ValueError(f"auth must be digest, basic or none, not {auth!r}")
        self.controller, self.solid, self.camera = controller, solid, camera
        self.flange_from_camera = np.asarray(flange_from_camera, float)
        self.world_from_base = np.eye(4) if world_from_base is None else np.asarray(world_from_base, float)
        self.scale = 1.0 / mm_per_unit(units, "scene units")   # unit per mm
        self.render = dict(render or {})
        self.host, self.port = host, int(port)
        self.user, self.password, self.auth, self.realm = user, password, auth, realm
        self.jpeg_quality = int(jpeg_quality)
        self.seed = int(seed)
        self.faults = []
        self.requests = []           # (path, status) log
        self.served = []             # sha256 of every complete 200 image body sent
        self._nonce_rng = random.Random(seed)
        self._nonces = set()
        self._lock = threading.Lock()
        self._count = 0
        self._stopping = threading.Event()
        self.server = None
        self._thread = None

    @property
    def url(self):
        return f"http://{self.host}:{self.port}"

    def inject(self, kind, count=1, **params):
        """Queue a fault for the next ``count`` image requests (-1: every request), after ``after`` good ones.

        kinds: ``status`` (``code``, default 500), ``unauthorized`` (401 whatever the
        credentials), ``slow`` (``delay`` s before answering), ``truncate`` (half the
        body; ``mode="length"`` keeps the full Content-Length, ``mode="close"`` sends
        none and closes), ``html`` (a 200 text/html page), ``garbage`` (200
        image/jpeg that is not a JPEG).
        """
        if kind not in ("status", "unauthorized", "slow", "truncate", "html", "garbage"):
            raise ValueError(f"unknown camera fault {kind!r}")
        with self._lock:
            self.faults.append({"kind": kind, "count": int(count), **params})

    def clear_faults(self):
        with self._lock:
            self.faults.clear()

    def _pop_fault(self, only=None):
        with self._lock:
            return pop_fault(self.faults, only)

    def world_from_camera(self):
        T = self.controller.pose_mm()
        T[:3, 3] *= self.scale
        return self.world_from_base @ T @ self.flange_from_camera

    def snapshot(self, width=None, height=None):
        """(BGR image, mask, world_from_camera) of what the camera sees now."""
        from stages.geometry.camera_model import Camera
        from stages.sim.simulate import render_view

        cam = self.camera
        if width and height and (width, height) != (cam.width, cam.height):
            s = width / cam.width
            K = cam.K.copy()
            K[0, :] *= s
            K[1, :] *= s
            K[0, 2] = (cam.K[0, 2] + 0.5) * s - 0.5
            K[1, 2] = (cam.K[1, 2] + 0.5) * s - 0.5
            cam = Camera.checked(width, height, K, cam.dist)
        T = self.world_from_camera()
        with self._lock:
            self._count += 1
            rng = np.random.default_rng([self.seed, self._count])
        image, mask = render_view(self.solid, cam, T, self.render, rng)
        return image, mask, T

    def _supported(self, w, h):
        cw, ch = self.camera.width, self.camera.height
        return w > 0 and h > 0 and w * ch == h * cw and w <= cw

    # --- HTTP -----------------------------------------------------------------------
    def start(self):
        sim = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            server_version = "Boa/0.94.14rc21"   # what many Axis firmwares answer with

            def log_message(self, fmt, *args):  # quiet: tests and the CLI print their own lines
                log.debug("sim camera: " + fmt, *args)

            def do_GET(self):  # noqa: N802 - http.server API
                sim._handle(self)

        self.server = ThreadingHTTPServer((self.host, self.port), Handler)
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]
        self._stopping.clear()
        self._thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="sim-camera", daemon=True)
        self._thread.start()
        return self

    def stop(self):
        self._stopping.set()
        if self.server is not None:
            self.server.shutdown()
            self.server.server_close()
            self.server = None
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def wait_ready(self, timeout_s=10.0):
        """Poll until the camera accepts a TCP connection and answers, with a deadline."""
        import http.client

        deadline = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < deadline:
            try:
                c = http.client.HTTPConnection(self.host, self.port, timeout=1.0)
                c.request("GET", "/")
                c.getresponse().read()
                c.close()
                return True
            except OSError as exc:
                last = exc
            time.sleep(0.02)
        raise ShapesilError(f"simulated camera at {self.url} not ready within {timeout_s:g} s ({last})")

    def _send(self, h, code, body, ctype="text/plain", headers=(), length=None, close=False):
        h.send_response(code)
        h.send_header("Content-Type", ctype)
        for k, v in headers:
            h.send_header(k, v)
        if length is not None:
            h.send_header("Content-Length", str(length))
        if close:
            h.send_header("Connection", "close")
            h.close_connection = True
        h.end_headers()
        try:
            h.wfile.write(body)
            h.wfile.flush()
        except OSError:
            pass
        self.requests.append((h.path, code))

    def _challenge(self):
        if self.auth == "basic":
            return f'Basic realm="{self.realm}"'
        nonce = "%032x" % self._nonce_rng.getrandbits(128)
        with self._lock:
            self._nonces.add(nonce)
        return f'Digest realm="{self.realm}", nonce="{nonce}", algorithm=MD5, qop="auth"'

    def _authorized(self, h):
        if self.auth == "none":
            return True
        header = h.headers.get("Authorization", "")
        if self.auth == "basic":
            if not header.startswith("Basic "):
                return False
            try:
                user, _, pw = base64.b64decode(header[6:]).decode().partition(":")
            except (ValueError, UnicodeDecodeError):
                return False
            return user == self.user and pw == self.password
        if not header.startswith("Digest "):
            return False
        p = dict((k, v1 or v2) for k, v1, v2 in re.findall(r'(\w+)=(?:"([^"]*)"|([^,\s]*))', header[7:]))
        if p.get("username") != self.user or p.get("realm") != self.realm or p.get("uri") != h.path:
            return False
        with self._lock:
            if p.get("nonce") not in self._nonces:
                return False
        md5 = lambda s: hashlib.md5(s.encode()).hexdigest()  # noqa: E731
        ha1 = md5(f"{self.user}:{self.realm}:{self.password}")
        ha2 = md5(f"GET:{p.get('uri')}")
        if p.get("qop") == "auth":
            expected = md5(f"{ha1}:{p.get('nonce')}:{p.get('nc')}:{p.get('cnonce')}:auth:{ha2}")
        else:
            expected = md5(f"{ha1}:{p.get('nonce')}:{ha2}")
        return p.get("response") == expected

    def _handle(self, h):
        parts = urlsplit(h.path)
        if parts.path != VAPIX_PATH:
            body = b"404 Not Found\n"
            return self._send(h, 404, body, length=len(body))
        # faults apply to authenticated requests: the 401 round trip does not use them up
        authorized = self._authorized(h)
        fault = self._pop_fault() if authorized else None
        kind = fault["kind"] if fault else None
        if kind == "slow":
            self._stopping.wait(float(fault.get("delay", 5.0)))
        if kind == "unauthorized" or not authorized:
            body = b"<HTML><HEAD><TITLE>401 Unauthorized</TITLE></HEAD><BODY>401 Unauthorized</BODY></HTML>\n"
            return self._send(h, 401, body, "text/html", [("WWW-Authenticate", self._challenge())], len(body))
        if kind == "status":
            code = int(fault.get("code", 500))
            body = f"{code} error\n".encode()
            return self._send(h, code, body, length=len(body))
        if kind == "html":
            body = b"<html><body>Please log in</body></html>\n"
            return self._send(h, 200, body, "text/html", length=len(body))
        if kind == "garbage":
            body = b"\x00" * 1000
            return self._send(h, 200, body, "image/jpeg", length=len(body))
        q = parse_qs(parts.query)
        w, hgt = self.camera.width, self.camera.height
        if "resolution" in q:
            m = re.fullmatch(r"(\d+)x(\d+)", q["resolution"][0])
            if not m or not self._supported(int(m.group(1)), int(m.group(2))):
                body = f"Error: resolution {q['resolution'][0]} is not supported\n".encode()
                return self._send(h, 400, body, length=len(body))
            w, hgt = int(m.group(1)), int(m.group(2))
        quality = self.jpeg_quality
        if "compression" in q:
            with contextlib.suppress(ValueError):
                quality = max(1, min(100, 100 - int(q["compression"][0])))
        import cv2

        image, _, _ = self.snapshot(w, hgt)
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        body = buf.tobytes()
        if kind == "truncate":
            half = body[: len(body) // 2]
            if fault.get("mode", "length") == "close":
                return self._send(h, 200, half, "image/jpeg", close=True)
            return self._send(h, 200, half, "image/jpeg", length=len(body), close=True)
        self.served.append(hashlib.sha256(body).hexdigest())
        return self._send(h, 200, body, "image/jpeg", length=len(body))


# --- both together, from a scene -------------------------------------------------------

def example_scene(units="mm", size=(60.0, 40.0, 30.0), centre=(650.0, -450.0, 330.0), width=320, height=240,
                  fov_deg=50.0, render=None, color=(200, 30, 30)):
    """A small box on a table in reach of a KR6-sized arm, seen from above (a Scene)."""
    from stages.sim.simulate import scene_from_dict

    k = 1.0 / mm_per_unit(units)
    centre = [c * k for c in centre]
    doc = {"format": "shapesil.scene/1", "units": units,
           "object": {"type": "box", "size": [s * k for s in size], "pose": {"position": centre},
                      "color": list(color)},
           "camera": {"width": int(width), "height": int(height), "fov_deg": float(fov_deg)},
           "views": [{"name": "overview", "azimuth_deg": 150.0, "elevation_deg": 60.0, "distance": 450.0 * k,
                      "focus": centre}]}
    if render:
        doc["render"] = dict(render)
    return scene_from_dict(doc, "example scene")


class SimHardware:
    """A simulated controller + its server (OpenOPC gateway or KukaVarProxy) + camera for one scene.

    A context manager. ``protocol`` "opc" or "kvp" chooses the controller's
    server (``self.server``; ``self.gateway`` or ``self.kvp``). ``values`` and
    ``real_style`` choose how the OPC server relays values (see SimGateway).
    ``handeye`` (optional) is ``(flange_from_camera, world_from_base)`` in the
    scene's unit; the default mount is :func:`default_flange_from_camera`. The
    robot starts at ``home_mm`` (base_from_flange, mm) or, by default, where the
    camera sees the scene's first view.
    """

    def __init__(self, scene, host="127.0.0.1", robot_port=0, camera_port=0, handeye=None, home_mm=None,
                 user="root", password="pass", auth="digest", time_scale=1.0, workspace=None, seed=0,
                 program_running=True, mode="#AUT", protocol="opc", values="typed", real_style="plain",
                 aliases=None, kvp_options=None):
        if protocol not in ("opc", "kvp"):
            raise ShapesilError(f"sim-hardware: unknown robot protocol {protocol!r} (opc or kvp)")
        self.protocol = protocol
        self.scene = scene
        self.units = scene.units
        s = mm_per_unit(self.units, "scene units")
        if handeye is None:
            self.flange_from_camera, self.world_from_base = default_flange_from_camera(s), np.eye(4)
        else:
            self.flange_from_camera = check_rigid(handeye[0], "flange_from_camera")
            self.world_from_base = np.eye(4) if handeye[1] is None else check_rigid(handeye[1], "world_from_base")
        if home_mm is None:
            _, wfc = scene.poses[0]
            T = invert(self.world_from_base) @ wfc @ invert(self.flange_from_camera)
            T[:3, 3] *= s
            home_mm = T
        self.controller = SimController(home_mm, workspace, time_scale=time_scale, program_running=program_running,
                                        mode=mode, seed=seed)
        self.gateway = self.kvp = None
        if protocol == "opc":
            self.server = self.gateway = SimGateway(self.controller, host, robot_port, values, real_style, aliases)
        else:
            self.server = self.kvp = SimKukaVarProxy(self.controller, host, robot_port, real_style=real_style,
                                                     **(kvp_options or {}))
        self.camera = SimCamera(self.controller, scene.solid, scene.camera, self.flange_from_camera,
                                self.world_from_base, self.units, scene.render, host, camera_port, user, password,
                                auth, seed=seed)

    def start(self, timeout_s=10.0):
        self.server.start()
        self.camera.start()
        self.server.wait_ready(timeout_s)
        self.camera.wait_ready(timeout_s)
        return self

    def stop(self):
        with contextlib.suppress(Exception):
            self.camera.stop()
        with contextlib.suppress(Exception):
            self.server.stop()
        self.controller.shutdown()

    @property
    def robot_url(self):
        """What ``capture --robot`` takes to reach the simulated controller."""
        host = f"[{self.server.host}]" if ":" in self.server.host else self.server.host
        return f"{self.protocol}://{host}:{self.server.port}"

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
        return False

    def object_radius(self):
        """Largest distance from the scene object's centre to its surface (world units)."""
        V, _ = self.scene.solid.mesh(32)
        return float(np.linalg.norm(V - self.scene.solid.centre, axis=1).max())

    def calibration_docs(self):
        """(camera.json dict, handeye.json dict) matching the simulated hardware exactly."""
        from stages.formats.fileformats import format_string

        cam = {"format": format_string("camera"), **self.scene.camera.to_dict(), "rms": 0.0,
               "note": "written by shapesil sim-hardware: the simulated camera's exact intrinsics"}
        cam.setdefault("dist", [0.0] * 5)
        he = {"format": format_string("handeye"), "units": self.units,
              "flange_from_camera": self.flange_from_camera.tolist(), "world_from_base": self.world_from_base.tolist(),
              "method": "simulated (exact)"}
        return cam, he

    def write_calibration(self, folder):
        """camera.json and handeye.json matching the simulation, and truth.json of the object (for evaluate)."""
        from stages.formats.fileformats import write_json
        from stages.sim.simulate import truth_dict

        folder = Path(folder)
        cam, he = self.calibration_docs()
        write_json(folder / "camera.json", cam)
        write_json(folder / "handeye.json", he)
        write_json(folder / "truth.json", truth_dict(self.scene.solid, self.units))
        return folder / "camera.json", folder / "handeye.json"

    def describe(self):
        robot = {"protocol": self.protocol, "address": self.server.address, "url": self.robot_url,
                 "program": self.controller.program, "home": self.controller.pos_act_string(),
                 "workspace": self.controller.workspace.to_dict()}
        if self.protocol == "opc":
            robot.update(gateway=self.server.address, opc_server=SERVER_NAME, values=self.server.values)
        else:
            robot.update(kukavarproxy=self.server.address)
        return {"robot": robot,
                "camera": {"url": self.camera.url + VAPIX_PATH, "auth": self.camera.auth, "user": self.camera.user,
                           "password": self.camera.password,
                           "resolution": f"{self.scene.camera.width}x{self.scene.camera.height}"},
                "units": self.units}


def run_sim_hardware(scene_path, calibration_dir, host="127.0.0.1", robot_port=None, camera_port=8080,
                     handeye_path=None, user="root", password="pass", auth="digest", time_scale=1.0,
                     overwrite=False, ready=None, stop_event=None, protocol="opc", values="typed"):
    """File-level entry for ``shapesil sim-hardware``: serve until ``stop_event`` is set (or Ctrl-C).

    Writes the matching camera.json and handeye.json into ``calibration_dir`` and
    calls ``ready(sim)`` once both servers answer. ``robot_port`` None: 7766 for
    the OpenOPC gateway, 7000 for KukaVarProxy.
    """
    from stages.formats.fileformats import check_output, read_json
    from stages.sim.simulate import read_scene

    scene = read_scene(scene_path)
    handeye = None
    if handeye_path is not None:
        doc = read_json(handeye_path, "handeye")
        if doc.get("units", scene.units) != scene.units:
            raise ShapesilError(f"{handeye_path}: units {doc.get('units')!r} differ from the scene's {scene.units!r}")
        handeye = (check_rigid(doc["flange_from_camera"], f"{handeye_path}: flange_from_camera"),
                   check_rigid(doc["world_from_base"], f"{handeye_path}: world_from_base") if "world_from_base" in doc else None)
    calibration_dir = Path(calibration_dir)
    for name in ("camera.json", "handeye.json", "truth.json"):
        check_output(calibration_dir / name, overwrite, inputs=[scene_path, handeye_path], command="sim-hardware",
                     writes=(name.split(".")[0], (".json",)))
    if robot_port is None:
        robot_port = PORTS[protocol]
    _check_can_listen(host)
    sim = SimHardware(scene, host, robot_port, camera_port, handeye, user=user, password=password, auth=auth,
                      time_scale=time_scale, protocol=protocol, values=values)
    try:
        sim.start()
    except Exception as exc:
        sim.stop()
        if isinstance(exc, ShapesilError) and "not ready" in str(exc):
            raise
        raise ShapesilError(f"sim-hardware: cannot listen on {host} ({_short(exc)}); choose other ports with "
                            "--robot-port/--camera-port (0 picks a free one)") from None
    try:
        sim.write_calibration(calibration_dir)
        if ready:
            ready(sim)
        stop_event = stop_event or threading.Event()
        while not stop_event.wait(0.2):
            pass
    finally:
        sim.stop()
    return sim


def _check_can_listen(host):
    """A clear error (before any server starts) when ``host`` is not an address of this machine."""
    try:
        infos = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ShapesilError(f"sim-hardware: cannot listen on {host} ({exc.strerror or exc})") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind(addr)
        except OSError as exc:
            raise ShapesilError(f"sim-hardware: cannot listen on {host} ({exc.strerror or exc}); use an address of "
                                "this machine (127.0.0.1 keeps it private)") from None


def _short(exc):
    text = str(exc).strip().splitlines()
    return text[-1] if text else type(exc).__name__
