"""The simulated hardware speaks the real protocols: the unmodified OpenOPC client and requests.

Servers bind free ports on 127.0.0.1, are polled for readiness with a deadline,
and are always shut down.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from polling import wait_until
from processes import with_ctrl_c

from stages.geometry.poses import apply, e6pos_to_matrix, invert, parse_e6pos
from stages.sim.krl_controller import DAT_PATH, SRC_PATH, parse_dat, program_name
from stages.sim.sim_hardware import (
    SERVER_NAME,
    VAPIX_PATH,
    SimController,
    SimGateway,
    SimHardware,
    SimWorkspace,
    example_scene,
)

PROJECT = Path(__file__).resolve().parents[1]


@pytest.fixture
def gateway():
    ctrl = SimController(time_scale=0.02, seed=1)
    gw = SimGateway(ctrl).start()
    gw.wait_ready()
    yield gw
    gw.stop()
    ctrl.shutdown()


@pytest.fixture
def opc(gateway):
    import OpenOPC

    client = OpenOPC.open_client(gateway.host, gateway.port)
    client.connect(SERVER_NAME)
    yield client
    try:
        client.close()
    except Exception:
        pass
    client._pyroRelease()


# --- the OpenOPC gateway interface ---------------------------------------------------------

def test_open_client_returns_a_proxy_and_servers_lists_the_robot(gateway):
    import OpenOPC
    import Pyro4

    client = OpenOPC.open_client(gateway.host, gateway.port)
    assert isinstance(client, Pyro4.Proxy)
    assert client.servers() == [SERVER_NAME]
    client.connect(SERVER_NAME, "localhost")
    assert len(gateway.service.get_clients()) == 1
    client.close()
    assert gateway.service.get_clients() == []
    with pytest.raises(Pyro4.errors.DaemonError, match="unknown object"):
        client.read("$POS_ACT")
    client._pyroRelease()


def test_read_shapes_match_openopc(opc):
    value, quality, ts = opc.read("$POS_ACT")
    assert quality == "Good" and isinstance(ts, str)
    assert set("XYZABC") <= set(parse_e6pos(value)) and "S" in parse_e6pos(value)
    rows = opc.read(["SHAPESIL_REQ", "NO_SUCH_ITEM", "$MODE_OP"])
    assert [r[0] for r in rows] == ["SHAPESIL_REQ", "NO_SUCH_ITEM", "$MODE_OP"]
    assert rows[0][1:3] == (0, "Good")
    assert rows[1][1:] == (None, "Error", None)
    assert rows[2][1] == "#AUT"
    assert opc.read("NO_SUCH_ITEM") == (None, "Error", None)


def test_write_shapes_match_openopc(opc, gateway):
    assert opc.write(("SHAPESIL_X", 612.5)) == "Success"
    assert opc.write([("SHAPESIL_Y", -3.0), ("$POS_ACT", "{X 0}"), ("NOPE", 1.0)]) == [
        ("SHAPESIL_Y", "Success"), ("$POS_ACT", "Error"), ("NOPE", "Error")]
    assert opc.write(("SHAPESIL_STATE", 1.5)) == "Error"          # INT refuses a fraction
    assert gateway.controller.vars["SHAPESIL_X"] == 612.5 and gateway.controller.vars["SHAPESIL_Y"] == -3.0


def test_numpy_values_do_not_cross_the_gateway(opc):
    # serpent cannot serialize numpy scalars: the reason the client sends plain floats
    with pytest.raises(Exception):
        opc.write(("SHAPESIL_X", np.float64(1.0)))


def test_list_properties_info(opc):
    names = opc.list()
    assert "SHAPESIL_REQ" in names and "$POS_ACT" in names
    assert opc.list("SHAPESIL_*", flat=True) == [n for n in names if n.startswith("SHAPESIL_")]
    assert opc.list("$POS*", include_type=True) == [("$POS_ACT", "Leaf")]
    props = opc.properties("SHAPESIL_X")
    assert props[0] == (0, "Item ID (virtual property)", "SHAPESIL_X")
    assert (1, "Item Canonical DataType", "VT_R8") in props
    assert (5, "Item Access Rights", "Read/Write") in props
    assert opc.properties("$POS_ACT", id=5) == "Read"
    assert opc.properties(["SHAPESIL_REQ"], id=1) == [("SHAPESIL_REQ", "VT_I4")]
    info = dict(opc.info())
    assert info["Protocol"] == "OpenOPC" and info["OPC Server"] == SERVER_NAME and info["State"] == "Running"


def test_connect_to_an_unknown_server_raises_opcerror(gateway):
    import OpenOPC
    import Pyro4

    from stages.robot.kuka_robot import _register_opc_exceptions

    _register_opc_exceptions(Pyro4, OpenOPC)
    client = OpenOPC.open_client(gateway.host, gateway.port)
    try:
        with pytest.raises(OpenOPC.OPCError, match="Cannot connect"):
            client.connect("Matrikon.OPC.Simulation")
        with pytest.raises(OpenOPC.OPCError, match="not connected"):
            client.read("$POS_ACT")
    finally:
        client._pyroRelease()


# --- the controller ----------------------------------------------------------------------------

def _command(opc, fields, n=1):
    """What the KRL program's client does: the target first, then the request number."""
    opc.write([(f"SHAPESIL_{k}", float(fields[k])) for k in "XYZABC"])
    assert opc.write(("SHAPESIL_REQ", n)) == "Success"


def test_motion_takes_realistic_time_and_arrives(gateway, opc):
    ctrl = gateway.controller
    ctrl.time_scale = 1.0
    start = e6pos_to_matrix(parse_e6pos(opc.read("$POS_ACT")[0]))
    target = {"X": 500.0, "Y": 0.0, "Z": 850.0, "A": 0.0, "B": 0.0, "C": 180.0}   # 50 mm down
    opc.write(("SHAPESIL_VEL", 100.0))
    t0 = time.monotonic()
    _command(opc, target)
    wait_until(lambda: opc.read("SHAPESIL_STATE")[0] == 1, 5, "the move to start")
    mid = e6pos_to_matrix(parse_e6pos(opc.read("$POS_ACT")[0]))
    wait_until(lambda: opc.read("SHAPESIL_ACK")[0] == 1, 5, "the request to be acknowledged")
    elapsed = time.monotonic() - t0
    assert 50 / 250 * 0.8 < elapsed < 50 / 250 + 1.0          # 250 mm/s at 100 %
    assert 850.0 <= mid[2, 3] <= start[2, 3] + 1e-6
    end = parse_e6pos(opc.read("$POS_ACT")[0])
    assert abs(end["Z"] - 850.0) < 0.2 and opc.read("SHAPESIL_STATE")[0] == 2      # 2: arrived (.dat)
    assert opc.read("SHAPESIL_SEQ")[0] == 1


def test_the_program_refuses_targets_outside_its_workspace(gateway, opc):
    ctrl = gateway.controller
    ctrl.workspace = SimWorkspace(max_reach=1000.0)
    before = opc.read("$POS_ACT")[0]
    _command(opc, {"X": 1500.0, "Y": 0.0, "Z": 400.0, "A": 0.0, "B": 0.0, "C": 180.0})
    wait_until(lambda: opc.read("SHAPESIL_ACK")[0] == 1, 5, "the refusal")
    assert opc.read("SHAPESIL_STATE")[0] == -1                                       # -1: refused (.dat)
    assert opc.read("$POS_ACT")[0] == before
    assert "reach" in ctrl.history[-1]["reason"]


def test_program_state_and_mode_are_reported(gateway, opc):
    ctrl = gateway.controller
    ctrl.stop_program()
    ctrl.set_mode("#T1")
    assert opc.read(["$PRO_STATE1", "$MODE_OP", "$PRO_NAME1[]"]) and opc.read("$PRO_STATE1")[0] == "#P_STOP"
    assert opc.read("$MODE_OP")[0] == "#T1"
    before = opc.read("$POS_ACT")[0]
    _command(opc, {"X": 500.0, "Y": 0.0, "Z": 880.0, "A": 0.0, "B": 0.0, "C": 180.0})
    assert opc.read("SHAPESIL_STATE")[0] == 0 and opc.read("SHAPESIL_ACK")[0] == 0   # a stopped program does not move
    ctrl.restart_program()          # the initialisation: ACK = REQ (the request is dropped), STATE = 0
    assert opc.read("SHAPESIL_ACK")[0] == 1 and opc.read("$PRO_STATE1")[0] == "#P_ACTIVE"
    assert opc.read("$POS_ACT")[0] == before and ctrl.history == []


# --- the camera ------------------------------------------------------------------------------

@pytest.fixture
def hardware():
    scene = example_scene(width=160, height=120)
    sim = SimHardware(scene, time_scale=0.02, seed=3).start()
    yield sim
    sim.stop()


def test_camera_challenges_with_digest_and_serves_the_view(hardware):
    import cv2
    import requests

    url = hardware.camera.url + VAPIX_PATH + "?resolution=160x120"
    r = requests.get(url, timeout=5)
    assert r.status_code == 401
    assert r.headers["WWW-Authenticate"].startswith("Digest ") and 'qop="auth"' in r.headers["WWW-Authenticate"]
    r = requests.get(url, auth=requests.auth.HTTPDigestAuth("root", "pass"), timeout=5)
    assert r.status_code == 200 and r.headers["Content-Type"] == "image/jpeg"
    assert hashlib.sha256(r.content).hexdigest() == hardware.camera.served[-1]
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (120, 160, 3)
    # the robot starts where the scene's first view sees the object: it is in the middle of the frame
    red = (img[:, :, 2].astype(int) - img[:, :, 1]) > 60
    vs, us = np.nonzero(red)
    assert red.sum() > 50 and abs(us.mean() - 79.5) < 8 and abs(vs.mean() - 59.5) < 8
    assert requests.get(url, auth=requests.auth.HTTPDigestAuth("root", "nope"), timeout=5).status_code == 401


def test_camera_renders_from_the_current_flange_pose(hardware):
    """world_from_camera = world_from_base @ base_from_flange($POS_ACT) @ flange_from_camera."""
    sim = hardware
    T_mm = sim.controller.pose_mm()
    expected = sim.world_from_base @ T_mm @ sim.flange_from_camera  # scene in mm
    assert np.allclose(sim.camera.world_from_camera(), expected)
    image, mask, T = sim.camera.snapshot()
    centre = sim.scene.solid.centre
    uv = sim.scene.camera.project(apply(invert(T), centre[None]))[0]
    vs, us = np.nonzero(mask)
    assert abs(us.mean() - uv[0]) < 3 and abs(vs.mean() - uv[1]) < 3


def test_camera_resolution_basic_auth_and_404(hardware):
    import requests

    cam = hardware.camera
    cam.auth = "basic"
    r = requests.get(cam.url + VAPIX_PATH + "?resolution=80x60", timeout=5)
    assert r.status_code == 401 and r.headers["WWW-Authenticate"] == 'Basic realm="AXIS_SIMULATED"'
    r = requests.get(cam.url + VAPIX_PATH + "?resolution=80x60", auth=("root", "pass"), timeout=5)
    assert r.status_code == 200
    import cv2

    assert cv2.imdecode(np.frombuffer(r.content, np.uint8), 1).shape == (60, 80, 3)
    r = requests.get(cam.url + VAPIX_PATH + "?resolution=100x60", auth=("root", "pass"), timeout=5)
    assert r.status_code == 400 and "not supported" in r.text
    assert requests.get(cam.url + "/index.html", timeout=5).status_code == 404


@pytest.mark.parametrize("kind,params,check", [
    ("status", {"code": 503}, lambda r: r.status_code == 503),
    ("html", {}, lambda r: r.status_code == 200 and r.headers["Content-Type"] == "text/html"),
    ("garbage", {}, lambda r: r.status_code == 200 and not r.content.startswith(b"\xff\xd8")),
    ("unauthorized", {"count": -1}, lambda r: r.status_code == 401),
    ("truncate", {"mode": "close"}, lambda r: r.content.startswith(b"\xff\xd8") and not r.content.endswith(b"\xff\xd9")),
])
def test_camera_fault_injection(hardware, kind, params, check):
    import requests

    hardware.camera.inject(kind, **params)
    r = requests.get(hardware.camera.url + VAPIX_PATH, auth=requests.auth.HTTPDigestAuth("root", "pass"), timeout=5)
    assert check(r)


def test_camera_slow_answer(hardware):
    import requests

    hardware.camera.inject("slow", delay=1.0)
    with pytest.raises(requests.exceptions.ReadTimeout):
        requests.get(hardware.camera.url + VAPIX_PATH, auth=requests.auth.HTTPDigestAuth("root", "pass"),
                     timeout=(2, 0.3))


def test_calibration_files_match_the_simulation(hardware, tmp_path):
    from stages.formats.fileformats import read_json

    cam_path, he_path = hardware.write_calibration(tmp_path)
    cam = read_json(cam_path, "camera")
    he = read_json(he_path, "handeye")
    assert cam["width"] == 160 and np.allclose(cam["K"], hardware.scene.camera.K)
    assert he["units"] == "mm" and np.allclose(he["flange_from_camera"], hardware.flange_from_camera)
    truth = read_json(tmp_path / "truth.json", "truth")
    assert np.allclose(truth["centre"], hardware.scene.solid.centre)


# --- the command ----------------------------------------------------------------------------------

def test_sim_hardware_command_serves_until_ctrl_c(tmp_path):
    import requests

    scene = tmp_path / "scene.json"
    scene.write_text('{"format": "shapesil.scene/1", "units": "mm", "object": {"type": "sphere", "radius": 25, '
                     '"pose": {"position": [600, -300, 300]}}, "camera": {"width": 160, "height": 120}, '
                     '"views": [{"azimuth_deg": 180, "elevation_deg": 60, "distance": 400, "focus": [600, -300, 300]}]}')
    env = {**os.environ, "PYTHONWARNINGS": "ignore::DeprecationWarning"}
    proc = subprocess.Popen([sys.executable, "-c", "from shapesil_cli.main import cli; cli()", "sim-hardware", str(scene), "-o",
                             str(tmp_path / "cal"), "--robot-port", "0", "--camera-port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=PROJECT, env=env,
                            preexec_fn=with_ctrl_c)
    try:
        lines = []
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not any("rehearse" in ln for ln in lines):
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
        text = "".join(lines) + proc.stdout.readline()
        assert "rehearse a capture with:" in text, text + proc.stderr.read()
        gw = re.search(r"gateway at 127\.0\.0\.1:(\d+)", text).group(1)
        url = re.search(r"(http://127\.0\.0\.1:\d+)/axis-cgi", text).group(1)
        assert f"--robot opc://127.0.0.1:{gw}" in text and "--target 600,-300,300" in text
        assert (tmp_path / "cal" / "camera.json").is_file() and (tmp_path / "cal" / "handeye.json").is_file()
        import OpenOPC

        client = OpenOPC.open_client("127.0.0.1", int(gw))
        client.connect(SERVER_NAME)
        assert client.read("$PRO_STATE1")[:2] == ("#P_ACTIVE", "Good")
        client.close()
        client._pyroRelease()
        r = requests.get(url + VAPIX_PATH, auth=requests.auth.HTTPDigestAuth("root", "pass"), timeout=10)
        assert r.status_code == 200 and r.content[:3] == b"\xff\xd8\xff"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
    assert proc.returncode == 0, err
    assert "simulated hardware stopped" in err


def test_sim_hardware_command_refuses_to_overwrite_calibration(tmp_path):
    from click.testing import CliRunner

    from shapesil_cli.main import cli

    (tmp_path / "cal").mkdir()
    (tmp_path / "cal" / "camera.json").write_text("{}")
    scene = tmp_path / "scene.json"
    scene.write_text('{"format": "shapesil.scene/1", "units": "mm", "object": {"type": "sphere", "radius": 25}, '
                     '"camera": {"width": 160, "height": 120}, "views": [{"azimuth_deg": 0, "elevation_deg": 60, "distance": 400}]}')
    res = CliRunner().invoke(cli, ["sim-hardware", str(scene), "-o", str(tmp_path / "cal"), "--robot-port", "0",
                                   "--camera-port", "0"])
    assert res.exit_code == 1
    assert "camera.json: already exists and shapesil did not write it" in res.output
    assert "Traceback" not in res.output


# --- the controller is the KRL program's, not the client's ------------------------------------------

def test_the_controller_takes_its_variables_from_the_dat():
    decls = parse_dat(DAT_PATH)
    assert {n: (d.type, d.value) for n, d in decls.items() if n in ("SHAPESIL_REQ", "SHAPESIL_VEL")} == {
        "SHAPESIL_REQ": ("INT", 0), "SHAPESIL_VEL": ("REAL", 20.0)}
    assert all(d.is_global for d in decls.values())
    assert program_name(SRC_PATH) == "SHAPESIL_SERVER"
    ctrl = SimController(time_scale=0.01)
    try:
        assert set(ctrl.vars) == set(decls) and ctrl.value("$PRO_NAME1[]") == "SHAPESIL_SERVER"
    finally:
        ctrl.shutdown()


def test_a_dat_without_a_variable_the_program_uses_is_refused(tmp_path):
    text = DAT_PATH.read_text().replace("DECL GLOBAL INT SHAPESIL_ACK=0", "DECL GLOBAL REAL SHAPESIL_ACK=0.0")
    dat = tmp_path / "shapesil_server.dat"
    dat.write_text(text)
    with pytest.raises(Exception, match="uses SHAPESIL_ACK as a GLOBAL INT, which the data list declares as GLOBAL REAL"):
        SimController(dat=dat)
    dat.write_text(DAT_PATH.read_text().replace("DECL GLOBAL INT SHAPESIL_REQ=0", ""))
    with pytest.raises(Exception, match="uses SHAPESIL_REQ as a GLOBAL INT, which the data list does not declare"):
        SimController(dat=dat)


def test_a_request_left_from_before_a_start_never_moves_the_arm():
    """INI: SHAPESIL_ACK = SHAPESIL_REQ, SHAPESIL_STATE = 0 (the .src, before its LOOP)."""
    ctrl = SimController(time_scale=0.01, program_running=False)
    try:
        before = ctrl.pose_mm()
        for k, v in {"X": 600.0, "Y": 0.0, "Z": 800.0, "A": 0.0, "B": 0.0, "C": 180.0}.items():
            assert ctrl.write(f"SHAPESIL_{k}", v)
        assert ctrl.write("SHAPESIL_REQ", 5) and ctrl.write("SHAPESIL_STATE", 2)
        ctrl.start_program()                      # from #P_RESET: the program runs from the top
        assert ctrl.vars["SHAPESIL_ACK"] == 5 and ctrl.vars["SHAPESIL_STATE"] == 0 and not ctrl.busy
        assert ctrl.history == [] and np.allclose(ctrl.pose_mm(), before)
    finally:
        ctrl.shutdown()


def test_a_request_written_during_a_move_is_taken_after_it_not_erased():
    """The program acknowledges the number it took (N), so request 2 written while 1 moves still runs."""
    ctrl = SimController(time_scale=0.3, seed=4)
    try:
        first = {"X": 600.0, "Y": 100.0, "Z": 800.0, "A": 0.0, "B": 0.0, "C": 180.0}
        second = {"X": 560.0, "Y": -80.0, "Z": 760.0, "A": 10.0, "B": 5.0, "C": 175.0}
        for k, v in first.items():
            ctrl.write(f"SHAPESIL_{k}", v)
        ctrl.write("SHAPESIL_REQ", 1)
        wait_until(lambda: ctrl.vars["SHAPESIL_STATE"] == 1, 5, "request 1 to start")
        for k, v in second.items():               # a client that does not wait: still not lost
            ctrl.write(f"SHAPESIL_{k}", v)
        ctrl.write("SHAPESIL_REQ", 2)
        wait_until(lambda: ctrl.vars["SHAPESIL_ACK"] == 2, 20, "request 2 to be acknowledged")
        assert [(h["request"], h["outcome"]) for h in ctrl.history] == [(1, "arrived"), (2, "arrived")]
        T = ctrl.pose_mm()
        assert np.linalg.norm(T[:3, 3] - [560.0, -80.0, 760.0]) < 0.2
    finally:
        ctrl.shutdown()


def test_values_typed_or_as_krl_text():
    import OpenOPC

    ctrl = SimController(time_scale=0.01)
    typed = SimGateway(ctrl).start()
    text = SimGateway(ctrl, values="strings", real_style="exponent").start()
    try:
        typed.wait_ready()
        text.wait_ready()
        rows = {}
        for gw in (typed, text):
            c = OpenOPC.open_client(gw.host, gw.port)
            c.connect(SERVER_NAME)
            rows[gw.values] = {r[0]: r[1] for r in c.read(["SHAPESIL_REQ", "SHAPESIL_VEL", "$STOPMESS", "$PRO_NAME1[]",
                                                           "$MODE_OP", "$OV_PRO"])}
            assert c.write(("SHAPESIL_X", "1.5E+02")) == "Success" and c.write(("SHAPESIL_REQ", "2.5")) == "Error"
            c.close()
            c._pyroRelease()
        assert rows["typed"] == {"SHAPESIL_REQ": 0, "SHAPESIL_VEL": 20.0, "$STOPMESS": False,
                                 "$PRO_NAME1[]": "SHAPESIL_SERVER", "$MODE_OP": "#AUT", "$OV_PRO": 100}
        assert rows["strings"] == {"SHAPESIL_REQ": "0", "SHAPESIL_VEL": "2.000000E+01", "$STOPMESS": "FALSE",
                                   "$PRO_NAME1[]": '"SHAPESIL_SERVER"', "$MODE_OP": "#AUT", "$OV_PRO": "100"}
        assert ctrl.vars["SHAPESIL_X"] == 150.0
    finally:
        typed.stop()
        text.stop()
        ctrl.shutdown()


# --- the command prints what works (issue 10) ------------------------------------------------------

SAMPLE_SCENE = PROJECT / "sample_data" / "box" / "scene.json"


def _start_sim_hardware(tmp_path, *extra):
    """sim-hardware on the sample box, free ports, in tmp_path; returns (proc, stdout text up to the command)."""
    env = {**os.environ, "PYTHONWARNINGS": "ignore::DeprecationWarning"}
    proc = subprocess.Popen([sys.executable, "-c", "from shapesil_cli.main import cli; cli()", "sim-hardware",
                             str(SAMPLE_SCENE), "-o", "sim-cal/", "--robot-port", "0", "--camera-port", "0", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=env,
                            preexec_fn=with_ctrl_c)
    lines = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not any("rehearse" in ln for ln in lines):
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
    lines.append(proc.stdout.readline())
    return proc, "".join(lines)


def _stop(proc):
    proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


@pytest.mark.parametrize("protocol", ["opc", "kvp"])
def test_the_printed_capture_command_works_first_time(tmp_path, protocol, monkeypatch):
    """Issue 10: the command sim-hardware prints is refused nowhere and ends with the planned orthogonal views;
    its --help example is that command; no path has a double slash."""
    import shlex

    from click.testing import CliRunner

    from shapesil_cli.main import cli
    from stages.formats.viewset import read_views

    proc, text = _start_sim_hardware(tmp_path, "--time-scale", "0.05", "--robot-protocol", protocol)
    try:
        assert "rehearse a capture with:" in text, text
        assert "//camera.json" not in text and not re.search(r"(?<!:)//", text), text
        cmd = shlex.split(text.strip().splitlines()[-1])
        assert cmd[:2] == ["shapesil", "capture"]
        if protocol == "opc":
            # the help's example is what it prints for this scene (ports as the defaults)
            robot_port = re.search(r"opc://127\.0\.0\.1:(\d+)", text).group(1)
            cam_port = re.search(r"http://127\.0\.0\.1:(\d+)", text).group(1)
            printed = " ".join(cmd).replace(f":{robot_port}", ":7766").replace(f":{cam_port}", ":8080")
            help_text = CliRunner().invoke(cli, ["sim-hardware", "--help"]).output
            block = help_text.split("Example:")[1].split("\n\n")[0]
            example = block[block.index("shapesil capture"):].replace("\\\n", " ")
            assert printed == " ".join(example.split())
        monkeypatch.chdir(tmp_path)
        res = CliRunner().invoke(cli, cmd[1:], catch_exceptions=False)   # exactly as printed
        assert res.exit_code == 0, res.output
        assert "refused" not in res.stderr and "warning" not in res.stderr and "not reached" not in res.stderr
        doc = json.loads((tmp_path / "capture" / "views.json").read_text())
        assert doc["capture"]["warnings"] == []
        assert [[a["result"] for a in v["robot"]["attempts"]] for v in doc["views"]] == [["reached"]] * 3
        vs = read_views(tmp_path / "capture" / "views.json")
        axes = np.array([v.world_from_camera[:3, 2] for v in vs.views])
        assert np.abs(axes @ axes.T - np.eye(3)).max() < 1e-3               # still mutually orthogonal
    finally:
        out, err = _stop(proc)
    assert proc.returncode == 0, err


def test_a_non_loopback_host_is_warned_about_loudly(tmp_path):
    from click.testing import CliRunner

    from shapesil_cli.main import cli

    # 192.0.2.1 (TEST-NET-1) is never this machine's: the warning comes first, then nothing can listen there
    res = CliRunner().invoke(cli, ["sim-hardware", str(SAMPLE_SCENE), "-o", str(tmp_path / "cal"), "--host",
                                   "192.0.2.1", "--robot-port", "0", "--camera-port", "0"])
    assert res.exit_code == 1, res.output
    assert ("WARNING: --host 192.0.2.1 is not a loopback address: anyone who can reach this machine can command the "
            "simulated robot through an OpenOPC gateway (Pyro4) that has no authentication, and read the camera with "
            "the default password ('root'/'pass')") in res.stderr
    assert "cannot listen on 192.0.2.1" in res.stderr and "Traceback" not in res.output
    res = CliRunner().invoke(cli, ["sim-hardware", str(SAMPLE_SCENE), "-o", str(tmp_path / "cal2"), "--host",
                                   "192.0.2.1", "--robot-protocol", "kvp", "--camera-password", "s3cret"])
    assert "a KukaVarProxy endpoint that has no authentication, and read the camera with digest auth as 'root'" in res.stderr


@pytest.mark.parametrize("host,loopback", [("127.0.0.1", True), ("127.0.0.2", True), ("::1", True), ("localhost", True),
                                           ("0.0.0.0", False), ("::", False), ("192.168.0.5", False), ("krc", False)])
def test_is_loopback(host, loopback):
    from stages.sim.sim_hardware import is_loopback

    assert is_loopback(host) is loopback
