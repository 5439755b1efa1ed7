"""Cameras for ``capture``: an HTTP snapshot camera (Axis VAPIX) and a local camera (``usb:N``).

``HttpCamera`` asks ``/axis-cgi/jpg/image.cgi?resolution=WxH`` (or any URL that
answers with a JPEG), authenticates the way the camera's 401 challenge asks
(Digest or Basic, through requests), and checks the answer: status 200, Content-Type
``image/jpeg``, the JPEG start and end markers, a complete body, and an image of
the calibrated size. The bytes are kept exactly as received. Server errors (5xx),
timeouts, dropped or truncated bodies are retried a few times before giving up.

``UsbCamera`` reads a camera on this machine through ``cv2.VideoCapture(N)``,
discarding a few buffered frames first so the image is taken after the robot
stopped, and stores it as a lossless PNG.

requests is imported only when an HTTP camera is used.
"""

from __future__ import annotations

import hashlib
import logging
import re
import time
from dataclasses import dataclass, field
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

import numpy as np

from stages.errors import ShapesilError
from stages.stage_options import option

log = logging.getLogger("shapesil")

VAPIX_PATH = "/axis-cgi/jpg/image.cgi"
JPEG_SOI = b"\xff\xd8\xff"
JPEG_EOI = b"\xff\xd9"


class CameraError(ShapesilError):
    """The camera did not deliver a good image."""


@dataclass
class Snapshot:
    data: bytes               # exactly what the camera sent (JPEG), or our lossless PNG for usb:N
    extension: str            # ".jpg" or ".png"
    content_type: str
    width: int
    height: int
    taken_at: float           # time.time() when the answer arrived
    attempts: int = 1
    info: dict = field(default_factory=dict)

    @property
    def sha256(self):
        return hashlib.sha256(self.data).hexdigest()

    def record(self):
        return {"content_type": self.content_type, "bytes": len(self.data), "sha256": self.sha256,
                "width": self.width, "height": self.height, "attempts": self.attempts, **self.info}


def check_jpeg(data, source):
    """Raise CameraError unless ``data`` is a complete JPEG; returns (width, height)."""
    import cv2

    if not data.startswith(JPEG_SOI):
        head = data[:16]
        raise CameraError(f"camera {source}: the answer is not a JPEG (starts with {head!r})")
    if not data.rstrip(b"\x00\r\n ").endswith(JPEG_EOI):
        raise CameraError(f"camera {source}: the JPEG is truncated ({len(data)} bytes, no end-of-image marker)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise CameraError(f"camera {source}: the JPEG ({len(data)} bytes) cannot be decoded")
    return img.shape[1], img.shape[0]


def vapix_url(url, resolution=None):
    """The still-image URL: a bare ``http://host[:port]`` gets the VAPIX path and ``resolution=WxH``."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ShapesilError(f"--camera-url {url!r}: expected http://HOST[:PORT][/PATH]")
    path = parts.path
    query = parse_qsl(parts.query, keep_blank_values=True)
    if path in ("", "/"):
        path = VAPIX_PATH
    if path == VAPIX_PATH and resolution and not any(k == "resolution" for k, _ in query):
        query.append(("resolution", f"{resolution[0]}x{resolution[1]}"))
    netloc = parts.hostname if parts.port is None else f"{parts.hostname}:{parts.port}"
    if ":" in parts.hostname:  # IPv6 literal
        netloc = f"[{parts.hostname}]" + ("" if parts.port is None else f":{parts.port}")
    clean = urlunsplit((parts.scheme, netloc, path, urlencode(query), ""))
    return clean, parts.username, parts.password


class HttpCamera:
    """A network camera answering a GET with one JPEG.

    ``resolution`` (w, h) is requested and checked; ``timeout`` is (connect, read)
    seconds; ``retries`` extra attempts are made after a 5xx, a timeout, a dropped
    connection or a truncated body (not after 401 or other 4xx).
    """

    def __init__(self, url, user=None, password=None, resolution=None, timeout=(3.0, 10.0), retries=2,
                 retry_delay_s=0.3):
        self.url, url_user, url_password = vapix_url(url, resolution)
        self.user = user if user is not None else url_user
        self.password = password if password is not None else url_password
        self.resolution = tuple(resolution) if resolution else None
        self.timeout = timeout if isinstance(timeout, tuple) else (float(timeout), float(timeout))
        self.retries = int(retries)
        self.retry_delay_s = float(retry_delay_s)
        self.scheme = None      # "digest" or "basic" once the camera asked
        self._session = None

    def describe(self):
        return {"url": self.url, "auth": self.scheme, "user": self.user,
                "resolution": None if self.resolution is None else f"{self.resolution[0]}x{self.resolution[1]}"}

    def _requests(self):
        import requests

        if self._session is None:
            self._session = requests.Session()
        return requests

    def close(self):
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def _set_auth(self, challenge):
        requests = self._requests()
        low = challenge.lower()
        if "digest" in low:
            scheme = "digest"
        elif "basic" in low:
            scheme = "basic"
        else:
            raise CameraError(f"camera {self.url}: asks for an authentication scheme shapesil does not speak "
                              f"({challenge!r}); Basic and Digest are supported")
        if self.user is None or self.password is None:
            raise CameraError(f"camera {self.url}: asks for {scheme.capitalize()} authentication (HTTP 401); give "
                              "--camera-user and --camera-password (or SHAPESIL_CAMERA_PASSWORD)")
        self.scheme = scheme
        self._session.auth = (requests.auth.HTTPDigestAuth(self.user, self.password) if scheme == "digest"
                              else requests.auth.HTTPBasicAuth(self.user, self.password))

    def _get_once(self):
        """One GET (plus the authentication round trip); returns the response with its body read."""
        resp = self._session.get(self.url, timeout=self.timeout)
        if resp.status_code == 401 and self.scheme is None:
            self._set_auth(resp.headers.get("WWW-Authenticate", ""))
            resp = self._session.get(self.url, timeout=self.timeout)
        if resp.status_code == 401:
            raise CameraError(f"camera {self.url}: rejected the credentials for user {self.user!r} (HTTP 401, "
                              f"{self.scheme.capitalize()} authentication); check --camera-user/--camera-password")
        return resp

    def snapshot(self):
        """Fetch one image; returns a Snapshot or raises CameraError."""
        requests = self._requests()
        last = None
        attempts = 0
        for attempt in range(self.retries + 1):
            attempts = attempt + 1
            if attempt:
                time.sleep(self.retry_delay_s * attempt)
            try:
                resp = self._get_once()
            except CameraError:
                raise
            except requests.exceptions.ConnectTimeout:
                last = f"no connection within {self.timeout[0]:g} s"
                continue
            except requests.exceptions.ReadTimeout:
                last = f"no answer within {self.timeout[1]:g} s"
                continue
            except requests.exceptions.ChunkedEncodingError as exc:
                m = re.search(r"IncompleteRead\((\d+) bytes read, (\d+) more expected\)", str(exc))
                got = f" after {m.group(1)} of {int(m.group(1)) + int(m.group(2))} bytes" if m else ""
                last = f"the image is truncated: the connection broke off{got}"
                continue
            except requests.exceptions.ConnectionError as exc:
                last = f"cannot connect ({_short(exc)})"
                continue
            except requests.exceptions.RequestException as exc:
                raise CameraError(f"camera {self.url}: request failed ({_short(exc)})") from None
            code = resp.status_code
            if code >= 500:
                last = f"HTTP {code} {resp.reason}"
                continue
            if code != 200:
                body = resp.text.strip().replace("\n", " ")[:120]
                raise CameraError(f"camera {self.url}: answered HTTP {code} {resp.reason}" + (f" ({body})" if body else ""))
            ctype = resp.headers.get("Content-Type", "")
            if ctype.split(";")[0].strip().lower() not in ("image/jpeg", "image/jpg"):
                raise CameraError(f"camera {self.url}: answered with Content-Type {ctype or 'none'!r}, not image/jpeg "
                                  "(is this the still-image URL?)")
            data = resp.content
            expected = resp.headers.get("Content-Length")
            if expected is not None and expected.isdigit() and int(expected) != len(data):
                last = f"truncated answer ({len(data)} of {expected} bytes)"
                continue
            try:
                w, h = check_jpeg(data, self.url)
            except CameraError as exc:
                if "truncated" in str(exc):
                    last = str(exc).split(": ", 1)[1]
                    continue
                raise
            if self.resolution and (w, h) != self.resolution:
                raise CameraError(f"camera {self.url}: the image is {w}x{h} but the calibration is for "
                                  f"{self.resolution[0]}x{self.resolution[1]}")
            return Snapshot(data, ".jpg", "image/jpeg", w, h, time.time(), attempts, {"url": self.url})
        raise CameraError(f"camera {self.url}: {last} (after {attempts} attempt{'s' if attempts > 1 else ''})")


class UsbCamera:
    """A camera on this machine through OpenCV: ``usb:N`` opens ``cv2.VideoCapture(N)``.

    ``flush`` frames are grabbed and discarded before each image, because drivers
    buffer a few and the first ones may predate the end of the move.
    ``capture_factory(index)`` returns the VideoCapture (tests pass one that reads files).
    """

    def __init__(self, index, resolution=None, flush=4, capture_factory=None, read_tries=5):
        self.index = index
        self.resolution = tuple(resolution) if resolution else None
        self.flush = int(flush)
        self.read_tries = int(read_tries)
        self._factory = capture_factory
        self.cap = None

    @property
    def name(self):
        return f"usb:{self.index}"

    def describe(self):
        return {"device": self.name, "resolution": None if self.resolution is None else
                f"{self.resolution[0]}x{self.resolution[1]}"}

    def open(self):
        import cv2

        cap = self._factory(self.index) if self._factory else cv2.VideoCapture(int(self.index))
        if cap is None or not cap.isOpened():
            raise CameraError(f"camera {self.name}: cannot open the device (is it connected, and not used by another program?)")
        if self.resolution:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.resolution[0])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.resolution[1])
        self.cap = cap
        return self

    def close(self):
        if self.cap is not None:
            self.cap.release()
            self.cap = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()
        return False

    def snapshot(self):
        import cv2

        if self.cap is None:
            self.open()
        for _ in range(self.flush):
            self.cap.grab()
        frame = None
        attempts = 0
        for attempts in range(1, self.read_tries + 1):
            ok, frame = self.cap.read()
            if ok and frame is not None and frame.size:
                break
            frame = None
        if frame is None:
            raise CameraError(f"camera {self.name}: no frame after {attempts} tries (device unplugged?)")
        if frame.ndim == 2:
            frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        h, w = frame.shape[:2]
        if self.resolution and (w, h) != self.resolution:
            raise CameraError(f"camera {self.name}: delivers {w}x{h} but the calibration is for "
                              f"{self.resolution[0]}x{self.resolution[1]} (the driver ignored the requested size)")
        ok, buf = cv2.imencode(".png", frame)
        if not ok:  # pragma: no cover - encoding a valid frame does not fail
            raise CameraError(f"camera {self.name}: cannot encode the frame")
        return Snapshot(buf.tobytes(), ".png", "image/png", w, h, time.time(), attempts, {"device": self.name})


@dataclass
class CameraSettings:
    """The camera a capture takes its images with (the ``[camera]`` options of ``capture``); the
    password is not here: it is never written to a config file (``--camera-password`` or the
    SHAPESIL_CAMERA_PASSWORD environment variable)."""

    SECTION = "camera"
    url: str | None = option(None, "HTTP snapshot camera, e.g. http://192.168.0.90 (Axis VAPIX path added).",
                             flag="--camera-url", kind="str", metavar="URL")
    spec: str | None = option(None, "A camera on this machine, through OpenCV.", flag="--camera", kind="str",
                              metavar="usb:N")
    user: str | None = option(None, "Camera user name (Basic or Digest, as the camera asks).", flag="--camera-user",
                              kind="str", metavar="USER")
    timeout_s: float = option(10.0, "Seconds to wait for an image.", flag="--camera-timeout", min=0.1)
    retries: int = option(2, "Extra attempts after a 5xx, timeout or truncated image.", flag="--camera-retries", min=0)
    settle_s: float = option(0.5, "Seconds to wait after arrival before the image.", flag="--settle", min=0)


def open_camera(spec=None, url=None, user=None, password=None, resolution=None, timeout=(3.0, 10.0), retries=2,
                capture_factory=None):
    """HttpCamera for ``url``, or UsbCamera for ``spec`` = ``usb:N``."""
    if url:
        return HttpCamera(url, user, password, resolution, timeout, retries)
    m = re.fullmatch(r"usb:(\d+)", str(spec or "").strip())
    if not m:
        raise ShapesilError(f"--camera {spec!r}: expected usb:N (a camera on this machine) or use --camera-url")
    return UsbCamera(int(m.group(1)), resolution, capture_factory=capture_factory)


def _short(exc):
    text = str(exc)
    m = re.search(r"\[Errno -?\d+\] ([^'\")]+)", text)
    if m:
        return m.group(1)
    return text[-160:]
