"""``shapesil capture --robot``: end to end against simulated hardware, every fault, --resume.

The simulated controller and camera run in this process on free loopback ports
(polled for readiness); the capture goes through the real CLI (CliRunner), the
unmodified OpenOPC client with Pyro4 (opc) or the unmodified py-openshowvar client
(kvp, KukaVarProxy's byte protocol), and requests. Motions are sped up
(time_scale). Every robot fault runs over both protocols and checks the message,
that the views taken so far are kept, and that --resume completes the capture.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from polling import wait_until
from processes import with_ctrl_c

from shapesil_cli.main import cli
from stages.formats.viewset import read_views
from stages.geometry.poses import apply, e6pos_to_matrix, parse_e6pos
from stages.sim.sim_hardware import SimHardware, example_scene

PROJECT = Path(__file__).resolve().parents[1]
CENTRE = (650.0, -450.0, 330.0)


ROBOT_PROTOCOLS = ["opc", "kvp"]


class Rig:
    def __init__(self, tmp_path, time_scale=0.01, width=160, height=120, scene=None, protocol="opc", **sim_kw):
        self.tmp = tmp_path
        self.protocol = protocol
        self.sim = SimHardware(scene or example_scene(width=width, height=height), time_scale=time_scale, seed=7,
                               protocol=protocol, **sim_kw).start()
        self.cam_json, self.he_json = self.sim.write_calibration(tmp_path / "cal")
        self.out = tmp_path / "capture"

    @property
    def ctrl(self):
        return self.sim.controller

    def args(self, *extra, password="pass", target=True):
        a = ["capture", "--robot", self.sim.robot_url,
             "--camera-url", self.sim.camera.url, "--camera-user", "root", "--camera-password", password,
             "--intrinsics", str(self.cam_json), "--handeye", str(self.he_json),
             # generous: the simulated camera and controller answer slowly on a loaded CI machine (a test of
             # a timeout gives its own, shorter value after these)
             "--settle", "0", "--move-timeout", "10", "--camera-timeout", "5", "--camera-retries", "1",
             "-o", str(self.out)]
        if target:
            a += ["--target", ",".join(map(str, CENTRE)), "--distance", "300"]
        return a + list(extra)

    def run(self, *extra, **kw):
        return CliRunner().invoke(cli, self.args(*extra, **kw), catch_exceptions=False)

    def resume(self, *extra):
        """--resume with only the connection options (the plan and calibration are the capture's own)."""
        a = ["capture", "--robot", self.sim.robot_url,
             "--camera-url", self.sim.camera.url, "--camera-user", "root", "--camera-password", "pass",
             "--settle", "0", "--move-timeout", "10", "--camera-timeout", "5", "-o", str(self.out), "--resume", *extra]
        return CliRunner().invoke(cli, a, catch_exceptions=False)

    def doc(self):
        return json.loads((self.out / "views.json").read_text())

    def stop(self):
        self.sim.stop()


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    yield r
    r.stop()


@pytest.fixture(params=ROBOT_PROTOCOLS)
def robot_rig(tmp_path, request):
    """A rig whose controller is reached through an OpenOPC gateway or KukaVarProxy."""
    r = Rig(tmp_path, protocol=request.param)
    yield r
    r.stop()


def assert_failed_safely(rig, res, message, kept):
    """The fault's message, exit 1, no traceback, no false alarm, ``kept`` views on disk."""
    assert res.exit_code == 1, res.output
    assert message in res.stderr or __import__("re").search(message, res.stderr), res.stderr
    assert "Traceback" not in res.output and "flag" not in res.stderr
    doc = rig.doc()
    assert len(doc["views"]) == kept and doc["capture"]["complete"] is False
    for v in doc["views"]:
        assert (rig.out / v["image"]).is_file()
    if kept:
        assert f"kept {kept} of 3 views" in res.stderr and "--resume" in res.stderr


def assert_resumes(rig, done_before):
    res = rig.resume()
    assert res.exit_code == 0, res.output
    assert f"resuming {rig.out}: {done_before} of 3 views already taken" in res.stderr
    doc = rig.doc()
    assert doc["capture"]["complete"] is True and [v["name"] for v in doc["views"]] == ["view_00", "view_01", "view_02"]
    read_views(rig.out / "views.json")
    return doc


# --- the normal capture ------------------------------------------------------------------------

def test_robot_capture_records_everything(robot_rig):
    rig = robot_rig
    res = rig.run()
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == str(rig.out / "views.json")
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("view ")]
    assert [ln.split(":")[0] for ln in lines] == ["view 1/3 view_00", "view 2/3 view_01", "view 3/3 view_02"]

    doc = rig.doc()
    cap = doc["capture"]
    assert doc["format"] == "shapesil.views/1" and doc["units"] == "mm"
    assert cap["complete"] is True and cap["source"] == "robot" and cap["warnings"] == []
    assert cap["robot_server"] == ("Shapesil.SimKRC.1" if rig.protocol == "opc" else f"KukaVarProxy {rig.sim.kvp.address}")
    assert cap["robot"]["protocol"] == rig.protocol
    assert (rig.out / cap["calibration"]["camera"]).read_bytes() == rig.cam_json.read_bytes()
    assert (rig.out / cap["calibration"]["handeye"]).read_bytes() == rig.he_json.read_bytes()
    assert cap["plan"]["kind"] == "ring" and cap["plan"]["target"] == list(CENTRE)
    assert cap["camera"]["auth"] == "digest" and cap["camera"]["user"] == "root"
    assert "pass" not in json.dumps(cap["camera"])

    vs = read_views(rig.out / "views.json")
    assert len(vs) == 3
    fc, wfb = rig.sim.flange_from_camera, rig.sim.world_from_base
    axes = []
    for v, d in zip(vs.views, doc["views"]):
        data = v.image.read_bytes()
        assert hashlib.sha256(data).hexdigest() == d["image_info"]["sha256"]
        assert d["image_info"]["sha256"] in rig.sim.camera.served           # exactly the served bytes
        reached = parse_e6pos(d["robot"]["reached"]["e6pos"])
        assert np.allclose(e6pos_to_matrix(reached), d["base_from_flange"], atol=1e-9)
        assert np.allclose(v.world_from_camera, wfb @ np.asarray(d["base_from_flange"]) @ fc, atol=1e-9)
        commanded = parse_e6pos(d["robot"]["commanded"]["e6pos"])
        assert np.linalg.norm(e6pos_to_matrix(commanded)[:3, 3] - e6pos_to_matrix(reached)[:3, 3]) < 0.5
        assert d["robot"]["arrival_error_mm"] < 0.5 and d["robot"]["attempts"][-1]["result"] == "reached"
        t = d["timestamps"]
        assert t["commanded"] <= t["reached"] <= t["image"]
        # centred: the target projects near the principal point of the reached view
        uv = v.camera.project(apply(v.camera_from_world, np.array([CENTRE])))[0]
        assert np.hypot(*(uv - v.camera.K[:2, 2])) < 1.0
        axes.append(v.world_from_camera[:3, 2])
    axes = np.array(axes)
    assert np.abs(axes @ axes.T - np.eye(3)).max() < 1e-3                   # mutually orthogonal
    assert not rig.ctrl.busy and rig.ctrl.vars["SHAPESIL_SEQ"] == 3
    assert [d["robot"]["driver"]["request"] for d in doc["views"]] == [1, 2, 3]


def test_quiet_capture_prints_only_the_path(rig):
    res = rig.run("-q")
    assert res.exit_code == 0 and res.stderr == "" and res.stdout.strip().endswith("views.json")


def test_usb_camera_on_the_robot(tmp_path):
    """The usb:N path through run_capture, with a VideoCapture reading files in place of a device."""
    import cv2

    from stages.robot.capture import PlanOptions, RobotCapture, run_capture
    from stages.robot.driver import MotionSettings
    from stages.robot.kuka_robot import RobotConfig
    from stages.robot.netcam import CameraSettings

    r = Rig(tmp_path)
    try:
        for i in range(20):
            cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), np.full((120, 160, 3), 5 * i, np.uint8))
        factory = lambda index: cv2.VideoCapture(str(tmp_path / "f%03d.png"), cv2.CAP_IMAGES)  # noqa: E731
        rc = RobotCapture(RobotConfig(r.sim.server.host, r.sim.server.port, motion=MotionSettings(move_timeout_s=3)), r.cam_json,
                          r.he_json, camera=CameraSettings(spec="usb:0", settle_s=0), plan=PlanOptions(CENTRE, 300.0),
                          camera_factory=factory)
        path = run_capture(r.out, robot=rc)
        doc = json.loads(path.read_text())
        assert [v["image"] for v in doc["views"]] == [f"images/view_0{i}.png" for i in range(3)]
        assert doc["views"][0]["image_info"]["device"] == "usb:0" and doc["capture"]["camera"]["device"] == "usb:0"
    finally:
        r.stop()


# --- faults --------------------------------------------------------------------------------------

def test_gateway_unreachable(robot_rig):
    rig = robot_rig
    rig.sim.server.stop()
    res = rig.run()
    what = "the OpenOPC gateway" if rig.protocol == "opc" else "KukaVarProxy"
    assert res.exit_code == 1 and f"cannot reach {what} at 127.0.0.1:" in res.stderr
    assert "Traceback" not in res.output and "flag" not in res.stderr and "may still" not in res.stderr
    assert not (rig.out / "views.json").exists() and not rig.out.exists()
    rig.sim.server.start()
    rig.sim.server.wait_ready()
    res = rig.run("--resume")               # nothing to resume yet: it starts the capture
    assert res.exit_code == 0, res.output
    assert rig.doc()["capture"]["complete"] is True


def test_connection_lost_mid_capture(robot_rig):
    rig = robot_rig
    rig.ctrl.inject("drop", after=1)
    res = rig.run()
    what = "the OpenOPC gateway" if rig.protocol == "opc" else "KukaVarProxy"
    assert_failed_safely(rig, res, f"lost the connection to {what}", kept=1)
    assert "the arm may still be finishing its move to view_01 (request 2)" in res.stderr
    wait_until(lambda: not rig.ctrl.busy, 5, "the program to finish the move")
    rig.sim.server.restart()
    rig.sim.server.wait_ready()
    assert_resumes(rig, 1)


def test_robot_not_reaching_stalled(robot_rig):
    rig = robot_rig
    rig.ctrl.inject("stall", after=1)
    res = rig.run("--move-timeout", "0.5")
    assert_failed_safely(rig, res, "robot did not reach view_01 within 0.5 s", kept=1)
    assert "still busy with that move" in res.stderr
    assert "the arm may still be finishing its move to view_01 (request 2)" in res.stderr
    res = rig.resume("--move-timeout", "0.3")   # the arm is stuck: the resume waits, then says so, moving nothing
    assert res.exit_code == 1 and "still busy with an earlier move after 0.3 s" in res.stderr
    rig.ctrl.restart_program()              # the operator's action: the program drops the request
    assert_resumes(rig, 1)


def test_robot_slow_then_retried_at_a_rotated_azimuth(robot_rig):
    rig = robot_rig
    rig.ctrl.inject("slow", after=2, duration_s=0.8)
    res = rig.run("--move-timeout", "0.5")
    assert res.exit_code == 0, res.output
    assert "did not reach view_02 within 0.5 s" in res.stderr and "trying a rotated azimuth" in res.stderr
    att = rig.doc()["views"][2]["robot"]["attempts"]
    assert [a["result"].split(":")[0] for a in att] == ["not reached", "reached"]
    assert att[1]["azimuth_deg"] == pytest.approx(((att[0]["azimuth_deg"] + 15 + 180) % 360) - 180)


def test_robot_stopping_short_is_retried(robot_rig):
    rig = robot_rig
    rig.ctrl.inject("short", offset_mm=3.0)
    res = rig.run()
    assert res.exit_code == 0, res.output
    assert "reported view_00 done but $POS_ACT is 3.00 mm" in res.stderr
    d = rig.doc()["views"][0]
    assert d["robot"]["attempts"][0]["result"].startswith("not reached")
    assert d["robot"]["arrival_error_mm"] < 0.5


def test_controller_error(robot_rig):
    rig = robot_rig
    rig.ctrl.inject("error", after=1)
    res = rig.run()
    assert_failed_safely(rig, res, "the controller stopped the program while moving to view_01", kept=1)
    assert "#P_STOP" in res.stderr
    res = rig.resume()                      # not restarted yet: refused before any command
    assert res.exit_code == 1 and "the KRL program is stopped" in res.stderr
    rig.ctrl.restart_program()
    assert_resumes(rig, 1)


def test_refused_view_is_retried_at_a_rotated_azimuth(robot_rig):
    rig = robot_rig
    rig.ctrl.inject("refuse", after=1)
    res = rig.run()
    assert res.exit_code == 0, res.output
    assert "the controller refused view_01" in res.stderr
    doc = rig.doc()
    d = doc["views"][1]
    planned = doc["capture"]["plan"]["views"][1]["azimuth_deg"]
    assert [a["result"].split(":")[0] for a in d["robot"]["attempts"]] == ["refused", "reached"]
    assert d["planned"]["azimuth_deg"] == pytest.approx(((planned + 15 + 180) % 360) - 180)
    assert d["planned"]["elevation_deg"] == pytest.approx(35.26, abs=0.01)
    # the views are no longer the planned orthogonal set: said at the end and recorded
    assert "warning: the views are not the planned mutually orthogonal set: view_01 at azimuth" in res.stderr
    assert "view coverage 0." in res.stderr and "(planned 1.00)" in res.stderr
    assert doc["capture"]["warnings"] and "view_01" in doc["capture"]["warnings"][0]


def test_every_pose_refused(robot_rig):
    rig = robot_rig
    rig.ctrl.inject("refuse", count=-1)
    res = rig.run("--retries", "2")
    assert_failed_safely(rig, res, r"view_00: no pose could be reached \(azimuth -?\d+ deg: refused", kept=0)
    assert res.stderr.count("refused:") == 3
    rig.ctrl.clear_faults()
    assert_resumes(rig, 0)


def test_camera_wrong_credentials(rig):
    res = rig.run(password="wrong")
    assert_failed_safely(rig, res, "rejected the credentials for user 'root' (HTTP 401, Digest", kept=0)
    assert_resumes(rig, 0)


def test_camera_server_error(rig):
    rig.sim.camera.inject("status", code=500, count=-1, after=1)
    res = rig.run()
    assert_failed_safely(rig, res, "HTTP 500 Internal Server Error (after 2 attempts)", kept=1)
    rig.sim.camera.clear_faults()
    assert_resumes(rig, 1)


def test_camera_timeout(rig):
    rig.sim.camera.inject("slow", delay=1.5, count=-1, after=2)
    res = rig.run("--camera-timeout", "0.3")
    assert_failed_safely(rig, res, "no answer within 0.3 s (after 2 attempts)", kept=2)
    rig.sim.camera.clear_faults()
    assert_resumes(rig, 2)


@pytest.mark.parametrize("kind,message", [
    ("html", "Content-Type 'text/html', not image/jpeg"),
    ("garbage", "the answer is not a JPEG"),
])
def test_camera_not_a_jpeg(rig, kind, message):
    rig.sim.camera.inject(kind, count=-1, after=1)
    res = rig.run()
    assert_failed_safely(rig, res, message, kept=1)
    rig.sim.camera.clear_faults()
    assert_resumes(rig, 1)


def test_camera_truncated(rig):
    rig.sim.camera.inject("truncate", count=-1, after=2, mode="length")
    res = rig.run()
    assert_failed_safely(rig, res, "the image is truncated: the connection broke off", kept=2)
    rig.sim.camera.clear_faults()
    assert_resumes(rig, 2)


def _interrupt_during_view_01(r, move_timeout="30"):
    """Run `shapesil capture` in a process, SIGINT it while the arm moves to view_01; returns its stderr."""
    env = {**os.environ, "PYTHONWARNINGS": "ignore::DeprecationWarning"}
    args = r.args()
    args[args.index("--move-timeout") + 1] = move_timeout
    proc = subprocess.Popen([sys.executable, "-c", "from shapesil_cli.main import cli; cli()", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=PROJECT, env=env,
                            preexec_fn=with_ctrl_c)
    try:
        wait_until(lambda: (r.ctrl.vars["SHAPESIL_SEQ"] == 1 and r.ctrl.vars["SHAPESIL_STATE"] == 1)
                   or proc.poll() is not None, 60, "the move to view_01 to start")
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    return err


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ROBOT_PROTOCOLS)
def test_ctrl_c_in_the_middle(tmp_path, protocol):
    """SIGINT to a real `shapesil capture` process while the arm moves to the second view: the message says
    the arm may still be finishing and what --resume will do; the client writes nothing after the signal."""
    r = Rig(tmp_path, time_scale=0.3, protocol=protocol)
    try:
        err = _interrupt_during_view_01(r)
        assert ("capture interrupted while moving to view_01: the arm may still be finishing its move to view_01 "
                "(request 2): the KRL program completes a PTP it has started") in err
        assert ("kept 1 of 3 views in " + str(r.out) + "; continue with --resume, which waits until the KRL program "
                "has finished whatever it was given (SHAPESIL_ACK = SHAPESIL_REQ), then takes view_01, view_02") in err
        assert "Traceback" not in err and "flag" not in err
        assert r.ctrl.writes[-1][1] == "SHAPESIL_REQ" and r.ctrl.writes[-1][2] == 2   # nothing written after
        wait_until(lambda: not r.ctrl.busy, 30, "the interrupted move to end")
        assert len(r.doc()["views"]) == 1
        r.ctrl.time_scale = 0.01
        assert_resumes(r, 1)
    finally:
        r.stop()


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ROBOT_PROTOCOLS)
def test_ctrl_c_then_resume_at_once_loses_no_command(tmp_path, protocol):
    """Issue 12's race: Ctrl-C during the move to view_01, then --resume while the arm is still in that PTP.
    Against a controller whose program resets only what the KRL resets, the resume waits for the running
    request, then commands view_01 again: reached at the planned azimuth at the first attempt, and every
    request the client wrote was executed (none erased). (The flag handshake failed this: the resumed
    command was wiped by the old move's closing reset and view_01 was taken at a rotated azimuth.)"""
    r = Rig(tmp_path, time_scale=0.3, protocol=protocol)
    try:
        _interrupt_during_view_01(r)
        assert r.ctrl.busy and r.ctrl.vars["SHAPESIL_STATE"] == 1, "the arm must still be moving for this test"
        res = r.resume("--move-timeout", "30")
        assert res.exit_code == 0, res.output
        doc = r.doc()
        assert doc["capture"]["complete"] is True and doc["capture"]["warnings"] == []
        plan = {d["name"]: d for d in doc["capture"]["plan"]["views"]}
        for v in doc["views"]:
            assert [a["result"] for a in v["robot"]["attempts"]] == ["reached"], v["robot"]["attempts"]
            assert v["planned"]["azimuth_deg"] == pytest.approx(plan[v["name"]]["azimuth_deg"])
        h = r.ctrl.history
        assert [(e["request"], e["outcome"]) for e in h] == [(1, "arrived"), (2, "arrived"), (3, "arrived"),
                                                             (4, "arrived")]
        assert np.allclose(h[1]["target"], h[2]["target"])     # request 3 is view_01 again, after 2 ended
        assert [v["robot"]["driver"]["request"] for v in doc["views"]] == [1, 3, 4]
    finally:
        r.stop()


def test_capture_through_an_opc_server_that_relays_krl_strings(tmp_path):
    """KUKA's OPC servers relay every value as KRL text: "SHAPESIL_SERVER" with its quotes, TRUE/FALSE,
    numbers in exponent notation, #ENUM, {E6POS: ...}. The capture starts and completes (the flag client
    refused it: 'the selected program is '"SHAPESIL_SERVER"', not SHAPESIL_SERVER')."""
    r = Rig(tmp_path, values="strings", real_style="exponent")
    try:
        res = r.run()
        assert res.exit_code == 0, res.output
        doc = r.doc()
        assert doc["capture"]["complete"] and len(doc["views"]) == 3
        assert "E+02" in doc["views"][0]["robot"]["reached"]["e6pos"]          # $POS_ACT as the server sent it
        assert all(v["robot"]["arrival_error_mm"] < 0.5 for v in doc["views"])
    finally:
        r.stop()


@pytest.mark.parametrize("extra,message", [
    (["--opc-server", "Other.Server"], "OPC error while connecting to OPC server 'Other.Server'"),
    (["--robot-item", "request=NOT_IN_THE_DAT"], "has no readable item(s) NOT_IN_THE_DAT"),
    (["--program", "OTHER"], "the selected program is 'SHAPESIL_SERVER', not OTHER"),
])
def test_failures_before_anything_was_commanded_raise_no_false_alarm(rig, extra, message):
    res = rig.run(*extra)
    assert res.exit_code == 1 and message in res.stderr, res.stderr
    for alarm in ("flag", "check the robot", "may still be finishing"):
        assert alarm not in res.stderr
    assert "SHAPESIL_REQ" not in {n for _, n, _ in rig.ctrl.writes}
    assert not rig.out.exists()


# --- the folder, resume, plan options ------------------------------------------------------------

def test_never_overwrites_without_overwrite(rig):
    assert rig.run().exit_code == 0
    first = rig.doc()["capture"]["started"]
    res = rig.run()
    assert res.exit_code == 1
    assert "already exists (use --overwrite to replace it, or --resume to continue an interrupted capture)" in res.stderr
    assert rig.doc()["capture"]["started"] == first
    res = rig.run("--overwrite")
    assert res.exit_code == 0 and rig.doc()["capture"]["started"] != first


def test_overwrite_replaces_the_capture_and_keeps_other_files(rig):
    assert rig.run().exit_code == 0
    (rig.out / "notes.txt").write_text("lighting was poor")
    (rig.out / "images" / "my_photo.jpg").write_bytes(b"mine")
    res = rig.run("--overwrite")
    assert res.exit_code == 0, res.output
    assert (rig.out / "notes.txt").read_text() == "lighting was poor"
    assert (rig.out / "images" / "my_photo.jpg").read_bytes() == b"mine"
    assert len(rig.doc()["views"]) == 3


def test_a_bad_calibration_file_leaves_no_folder(rig, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    res = CliRunner().invoke(cli, [a if a != str(rig.cam_json) else str(bad) for a in rig.args()])
    assert res.exit_code == 1 and "bad.json: missing \"format\"" in res.stderr
    assert not rig.out.exists()


def test_overwrite_refuses_a_folder_that_is_not_a_capture(rig):
    rig.out.mkdir()
    (rig.out / "thesis.tex").write_text("precious")
    res = rig.run("--overwrite")
    assert res.exit_code == 1 and "is not a capture folder (no views.json); refusing to delete it" in res.stderr
    assert (rig.out / "thesis.tex").read_text() == "precious"


def test_resume_a_complete_capture_does_nothing(rig):
    assert rig.run().exit_code == 0
    seq = rig.ctrl.vars["SHAPESIL_SEQ"]
    res = rig.resume()
    assert res.exit_code == 0 and "already complete (3 views); nothing to do" in res.stderr
    assert rig.ctrl.vars["SHAPESIL_SEQ"] == seq


def test_resume_keeps_the_calibration_and_plan(rig, tmp_path):
    rig.sim.camera.inject("status", code=503, count=-1, after=1)
    assert rig.run().exit_code == 1
    rig.sim.camera.clear_faults()
    other = tmp_path / "other_handeye.json"
    d = json.loads(rig.he_json.read_text())
    d["flange_from_camera"][0][3] += 1.0
    other.write_text(json.dumps(d))
    res = rig.resume("--handeye", str(other))
    assert res.exit_code == 1 and "differs from the handeye calibration this capture started with" in res.stderr
    res = rig.resume("--target", "600,-450,330")
    assert res.exit_code == 1 and "planned around target [650.0, -450.0, 330.0]; drop --target" in res.stderr
    res = rig.resume("--handeye", str(rig.he_json))
    assert res.exit_code == 0, res.output


def test_workspace_rotates_the_ring(rig):
    res = rig.run("--max-reach", "1200", "--azimuth", str(math.degrees(math.atan2(-450, 650))))
    assert res.exit_code == 0, res.output
    assert "plan: rotated the ring by" in res.stderr
    plan = rig.doc()["capture"]["plan"]
    assert plan["rotation_deg"] != 0
    for v in rig.doc()["views"]:
        assert np.linalg.norm(np.asarray(v["base_from_flange"])[:3, 3]) <= 1200


def test_workspace_too_small(rig):
    res = rig.run("--max-reach", "500")
    assert res.exit_code == 1 and "no ring of views at this target and distance fits the workspace" in res.stderr


def test_explicit_poses(rig, tmp_path):
    from stages.geometry.poses import format_e6pos, matrix_to_e6pos
    from stages.robot.view_planning import flange_target, plan_views

    views = plan_views(np.array(CENTRE), 280.0, 4, 10.0)
    lines = [format_e6pos(matrix_to_e6pos(flange_target(v.world_from_camera, rig.sim.flange_from_camera)), 4)
             for v in views]
    poses = tmp_path / "poses.txt"
    poses.write_text("\n".join(lines) + "\n")
    res = CliRunner().invoke(cli, [a for a in rig.args(target=False)] + ["--poses", str(poses)])
    assert res.exit_code == 0, res.output
    doc = rig.doc()
    assert doc["capture"]["plan"]["kind"] == "poses" and len(doc["views"]) == 4
    for v, planned in zip(doc["views"], views):
        assert np.allclose(np.asarray(v["world_from_camera"])[:3, 3], planned.world_from_camera[:3, 3], atol=0.5)


def test_mode_not_allowed(rig):
    rig.ctrl.set_mode("#T1")
    res = rig.run()
    assert res.exit_code == 1 and "operating mode #T1 does not allow this capture" in res.stderr
    assert rig.ctrl.vars["SHAPESIL_SEQ"] == 0
    assert rig.run("--allow-mode", "T1", "--overwrite").exit_code == 0


@pytest.mark.parametrize("args,message", [
    (["capture", "-o", "x"], "give either --robot HOST"),
    (["capture", "--robot", "h", "--from-dir", ".", "-o", "x"], "give either --robot HOST"),
    (["capture", "--robot", "h", "-o", "x"], "needs one camera"),
    (["capture", "--robot", "h", "--camera", "usb:0", "--target", "1,2,3", "-o", "x"], "--target needs --distance"),
    (["capture", "--robot", "h", "--camera", "usb:0", "--target", "1,2", "-o", "x"], "target needs 3 numbers, got 2"),
    (["capture", "--from-dir", ".", "--camera-url", "http://c", "-o", "x"], "apply to --robot captures"),
    (["capture", "--robot", "h", "--camera", "usb:0", "--views", "2", "-o", "x"], "--views"),
])
def test_usage_errors(args, message):
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2 and message in res.output


def test_missing_calibration_is_a_clear_error(rig, tmp_path):
    args = rig.args()
    args[args.index("--intrinsics") + 1] = str(tmp_path / "nope.json")
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 1 and "nope.json: no such file" in res.stderr and "Traceback" not in res.output


def test_help_has_an_example():
    res = CliRunner().invoke(cli, ["capture", "--help"])
    assert res.exit_code == 0 and "Examples:" in res.output and "--resume" in res.output
    assert "CAPTURE_DIR" not in res.output   # no argument has that name: the folder is --output's


def test_joint_limits_from_a_urdf(rig, tmp_path):
    """A URDF whose A1 cannot turn towards the object: planning refuses before any motion."""
    from test_view_planning import KR6_LIKE

    # a longer arm (KR 16-like upper arm and forearm) that reaches the far views of the ring
    arm = KR6_LIKE.replace('xyz="0.455 0 0"', 'xyz="0.680 0 0"').replace('xyz="0.420 0 0"', 'xyz="0.670 0 0"')
    urdf = tmp_path / "kr6.urdf"
    urdf.write_text(arm.format(a1lo=-0.3, a1hi=0.3))
    res = rig.run("--robot-model", str(urdf))
    assert res.exit_code == 1, res.output
    assert "no joint solution within the joint limits of kr6.urdf" in res.stderr
    assert rig.ctrl.vars["SHAPESIL_SEQ"] == 0
    urdf.write_text(arm.format(a1lo=-2.967, a1hi=2.967))
    res = rig.run("--robot-model", str(urdf))
    assert res.exit_code == 0, res.output
    assert rig.doc()["capture"]["workspace"]["model"]["source"] == "kr6.urdf"


# --- acceptance: capture -> segment -> carve -> fit, through the real commands -----------------

@pytest.mark.slow
@pytest.mark.parametrize("protocol", ROBOT_PROTOCOLS)
def test_acceptance_robot_capture_to_superquadric(tmp_path, protocol):
    """Simulated hardware + the unmodified OpenOPC client (opc) or py-openshowvar (kvp) + requests: capture
    --robot, segment, carve, fit --views recover a 60 mm object with IoU >= 0.85 and centre error <= 2 mm."""
    from stages.sim.simulate import scene_from_dict

    centre = [650.0, -450.0, 330.0]
    scene = scene_from_dict({
        "format": "shapesil.scene/1", "units": "mm",
        "object": {"type": "box", "size": [60.0, 40.0, 30.0], "color": [200, 30, 30],
                   "pose": {"position": centre, "euler_zyz_deg": [25.0, 12.0, -10.0]}},
        "camera": {"width": 640, "height": 480, "fov_deg": 50.0},
        "render": {"style": "realistic", "seed": 11},
        "views": [{"name": "overview", "azimuth_deg": 150.0, "elevation_deg": 60.0, "distance": 450.0, "focus": centre}]})
    r = Rig(tmp_path, scene=scene, protocol=protocol)
    try:
        runner = CliRunner()
        res = runner.invoke(cli, r.args()[:-4] + ["--target", ",".join(map(str, centre)), "--distance", "260"],
                            catch_exceptions=False)
        assert res.exit_code == 0, res.output
        cap = tmp_path / "capture"
        steps = [
            ["segment", str(cap), "-o", str(tmp_path / "seg")],
            ["carve", str(tmp_path / "seg" / "views.json"), "-o", str(tmp_path / "cloud.ply")],
            ["fit", str(tmp_path / "cloud.ply"), "--views", str(tmp_path / "seg" / "views.json"),
             "-o", str(tmp_path / "superquadric.json")],
            ["evaluate", str(tmp_path / "superquadric.json"), "--truth", str(tmp_path / "cal" / "truth.json")],
        ]
        for step in steps:
            res = runner.invoke(cli, step, catch_exceptions=False)
            assert res.exit_code == 0, f"{step[0]}: {res.output}"
        ev = json.loads(res.stdout)
        print(f"\nacceptance (robot, {protocol}): IoU {ev['iou']:.4f}, centre error {ev['centre_error']:.3f} mm, "
              f"v_f {ev['volume_fraction']:.4f}")
        assert ev["iou"] >= 0.85
        assert ev["centre_error"] <= 2.0
    finally:
        r.stop()


def test_target_from_an_overview_image(tmp_path):
    """No --target: an image from the current pose, segmented, locates the object on the table."""
    from stages.sim.simulate import scene_from_dict

    # a 60 mm ball resting on the table z = 300 mm, the arm looking at it from above
    centre = [640.0, -420.0, 330.0]
    scene = scene_from_dict({
        "format": "shapesil.scene/1", "units": "mm",
        "object": {"type": "sphere", "radius": 30.0, "color": [200, 30, 30], "pose": {"position": centre}},
        "camera": {"width": 320, "height": 240, "fov_deg": 50.0},
        "views": [{"azimuth_deg": 160.0, "elevation_deg": 65.0, "distance": 500.0,
                   "focus": [centre[0] + 40.0, centre[1] - 30.0, 300.0]}]})
    r = Rig(tmp_path, scene=scene)
    try:
        res = r.run("--table-z", "300", target=False)
        assert res.exit_code == 0, res.output
        assert "overview: object near" in res.stderr
        plan = r.doc()["capture"]["plan"]
        assert (r.out / plan["overview"]["image"]).is_file()
        assert np.linalg.norm(np.array(plan["target"]) - centre) < 4.0
        assert plan["overview"]["radius"] == pytest.approx(30.0, rel=0.1)
        for v in read_views(r.out / "views.json").views:      # the ball is centred in every view
            uv = v.camera.project(apply(v.camera_from_world, np.array([centre])))[0]
            assert np.hypot(*(uv - v.camera.K[:2, 2])) < 6.0
    finally:
        r.stop()


def test_print_config_then_config_round_trips_the_option_groups(tmp_path):
    """capture's settings are declared once, in four groups ([camera], [robot], [workspace], [views]);
    --print-config writes them and --config reads them back to the same text. The password is never written."""
    args = ["capture", "--print-config", "--speed", "30", "--poll-interval", "0.02", "--min-height", "120",
            "--camera-timeout", "3", "--settle", "0.2", "--view-count", "4", "--distance", "0.4",
            "--camera-password", "secret"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    text = res.stdout
    for table, line in (("[camera]", "settle_s = 0.2"), ("[robot]", "speed_percent = 30.0"),
                        ("[robot]", "poll_interval_s = 0.02"), ("[workspace]", "min_z = 120.0"),
                        ("[views]", "n_views = 4"), ("[views]", "distance = 0.4")):
        assert table in text and line in text, line
    assert "secret" not in text and "camera_password" not in text
    (tmp_path / "capture.toml").write_text(text)
    again = CliRunner().invoke(cli, ["capture", "--config", str(tmp_path / "capture.toml"), "--print-config"])
    assert again.exit_code == 0, again.output
    assert again.stdout == text


def test_print_config_then_config_round_trips_target_and_shoulder(tmp_path):
    res = CliRunner().invoke(cli, ["capture", "--print-config", "--target", "0.6,-0.4,0.3", "--shoulder", "0,0,400"])
    assert res.exit_code == 0 and "target = [0.6, -0.4, 0.3]" in res.stdout and "shoulder = [0.0, 0.0, 400.0]" in res.stdout
    (tmp_path / "capture.toml").write_text(res.stdout)
    again = CliRunner().invoke(cli, ["capture", "--config", str(tmp_path / "capture.toml"), "--print-config"])
    assert again.exit_code == 0, again.output
    assert again.stdout == res.stdout
