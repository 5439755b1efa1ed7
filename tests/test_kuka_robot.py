"""KukaRobot against the simulated controller, through the unmodified OpenOPC client (Pyro4) and the
unmodified py-openshowvar client (KukaVarProxy), with values typed and as KRL strings.

The controller model is written from the KRL program (stages/sim/krl_controller.py); the
numbers used below (STATE 2 arrived, -1 refused, ACK = REQ idle) are the .dat's."""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest
from polling import wait_until

from stages.errors import ShapesilError
from stages.geometry.poses import e6pos_to_matrix, matrix_to_e6pos, parse_e6pos
from stages.robot.kuka_robot import (
    REQ_MAX,
    ControllerError,
    KukaRobot,
    MoveNotReached,
    MoveRefused,
    RobotConfig,
    RobotConnectionError,
    RobotError,
    mm_per_unit,
    parse_items,
    parse_robot_address,
    pose_error,
)
from stages.robot.driver import MotionSettings
from stages.sim.sim_hardware import SimController, SimGateway, SimKukaVarProxy

MOTION_FIELDS = {"speed_percent", "move_timeout_s", "position_tol_mm", "angle_tol_deg", "poll_interval_s", "comm_timeout_s"}

TARGET = {"X": 620.0, "Y": -150.0, "Z": 700.0, "A": 15.0, "B": 10.0, "C": 175.0}
OTHER = {"X": 560.0, "Y": 120.0, "Z": 760.0, "A": -20.0, "B": 5.0, "C": 170.0}
PROTOCOLS = ["opc", "opc-strings", "kvp"]


class Sim:
    def __init__(self, kind, time_scale=0.01, **kvp):
        self.kind = kind
        self.ctrl = SimController(time_scale=time_scale, seed=2)
        if kind == "kvp":
            self.server = SimKukaVarProxy(self.ctrl, **kvp).start()
        else:
            values = "strings" if kind == "opc-strings" else "typed"
            self.server = SimGateway(self.ctrl, values=values, real_style="exponent").start()
        self.server.wait_ready()

    @property
    def protocol(self):
        return "kvp" if self.kind == "kvp" else "opc"

    def config(self, **kw):
        kw.setdefault("move_timeout_s", 3.0)
        kw.setdefault("comm_timeout_s", 3.0)
        kw.setdefault("poll_interval_s", 0.01)
        motion = {k: kw.pop(k) for k in list(kw) if k in MOTION_FIELDS}
        return RobotConfig(host=self.server.host, port=self.server.port, protocol=self.protocol,
                           motion=MotionSettings(**motion), **kw)

    def stop(self):
        self.server.stop()
        self.ctrl.shutdown()


@pytest.fixture(params=PROTOCOLS)
def sim(request):
    s = Sim(request.param)
    yield s
    s.stop()


@pytest.fixture
def opc():
    s = Sim("opc")
    yield s
    s.stop()


@pytest.fixture
def kvp():
    s = Sim("kvp")
    yield s
    s.stop()


def client_writes(ctrl):
    return {name for _, name, _ in ctrl.writes}


def test_move_confirms_arrival_against_pos_act(sim):
    ctrl = sim.ctrl
    with KukaRobot(sim.config()) as robot:
        res = robot.move_to(TARGET, "view_00")
    dist, ang = res.errors
    assert dist < 0.2 and ang < 0.05
    reached = parse_e6pos(res.reached.text)
    assert "S" in reached and "E6" in reached
    assert res.info == {"request": 1, "seq": 1} and res.reached_at >= res.commanded_at
    assert np.allclose(res.reached.base_from_flange, ctrl.pose_mm(), atol=1e-3)
    assert ctrl.vars["SHAPESIL_ACK"] == ctrl.vars["SHAPESIL_REQ"] == 1 and ctrl.vars["SHAPESIL_STATE"] == 2
    # only the client's variables were written by the client: never ACK, STATE or SEQ
    assert client_writes(ctrl) == {"SHAPESIL_X", "SHAPESIL_Y", "SHAPESIL_Z", "SHAPESIL_A", "SHAPESIL_B", "SHAPESIL_C",
                                   "SHAPESIL_VEL", "SHAPESIL_REQ"}
    # and REQ last, after the whole target
    names = [n for _, n, _ in ctrl.writes]
    assert names[-1] == "SHAPESIL_REQ"


def test_matrix_targets_and_consecutive_requests(sim):
    with KukaRobot(sim.config()) as robot:
        r1 = robot.move_to(e6pos_to_matrix(TARGET), "a")
        r2 = robot.move_to(e6pos_to_matrix(OTHER), "b")
    assert (r1.info["request"], r2.info["request"]) == (1, 2)
    assert pose_error(r2.reached.base_from_flange, e6pos_to_matrix(OTHER))[0] < 0.2
    assert [h["outcome"] for h in sim.ctrl.history] == ["arrived", "arrived"]


def test_only_plain_python_values_are_sent(opc):
    with KukaRobot(opc.config()) as robot:
        robot.move_to({k: np.float64(v) for k, v in TARGET.items()})
    writes = [args[0] for name, args in opc.server.calls if name == "write"]
    values = [v for w in writes for _, v in (w if isinstance(w[0], (list, tuple)) else [w])]
    assert values and all(type(v) in (float, int, bool) for v in values)


def test_kukavarproxy_gets_krl_literals(kvp):
    with KukaRobot(kvp.config()) as robot:
        robot.move_to(TARGET)
    writes = {name: value for fn, name, value, status in kvp.server.requests if fn == 1}
    assert writes["SHAPESIL_REQ"] == "1" and writes["SHAPESIL_X"] == "620.000000"
    assert all(status == "ok" for *_, status in kvp.server.requests)


def test_refused_target_raises_and_the_next_one_goes(sim):
    sim.ctrl.inject("refuse")
    with KukaRobot(sim.config()) as robot:
        with pytest.raises(MoveRefused, match="refused view_01.*INVERSE"):
            robot.move_to(TARGET, "view_01")
        assert robot.stop() == ""                       # refused: nothing is moving
        assert robot.move_to(TARGET).info["request"] == 2


def test_stopping_short_is_not_arrival(sim):
    sim.ctrl.inject("short", offset_mm=4.0)
    with KukaRobot(sim.config()) as robot:
        with pytest.raises(MoveNotReached, match=r"reported view_02 done but \$POS_ACT is 4\.00 mm"):
            robot.move_to(TARGET, "view_02")


def test_a_stalled_move_times_out_reports_busy_and_writes_nothing_more(sim):
    ctrl = sim.ctrl
    ctrl.inject("stall")
    with KukaRobot(sim.config(move_timeout_s=0.5)) as robot:
        with pytest.raises(MoveNotReached, match="did not reach view_00 within 0.5 s.*request 1 not acknowledged") as exc:
            robot.move_to(TARGET, "view_00")
        assert exc.value.busy
        assert "may still be finishing its move to view_00 (request 1)" in robot.stop()
        n_writes = len(ctrl.writes)
        assert not robot.wait_idle(0.1)
        assert len(ctrl.writes) == n_writes            # no flag to clear: the client writes nothing
        ctrl.restart_program()                          # the operator: the program drops request 1
        assert robot.wait_idle(1.0)
        assert robot.move_to(TARGET).info["request"] == 2


def test_controller_stop_during_the_move(sim):
    sim.ctrl.inject("error", fraction=0.3)
    with KukaRobot(sim.config()) as robot:
        with pytest.raises(ControllerError, match=r"stopped the program while moving to view_00 .*#P_STOP.*--resume"):
            robot.move_to(TARGET, "view_00")
        assert robot.stop() == ""


def _move_in_thread(robot, ctrl, view):
    """Start ``robot.move_to(TARGET, view)`` in a thread; return (thread, outcome dict with "r" or "e")
    once the program has started moving."""
    done = {}

    def run():
        try:
            done["r"] = robot.move_to(TARGET, view)
        except RobotError as exc:
            done["e"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    wait_until(lambda: ctrl.vars["SHAPESIL_STATE"] == 1, 10, "the move to start")
    return t, done


def test_a_stopped_program_started_again_finishes_the_move(sim):
    """The start key continues a stopped PTP; the request is acknowledged then (KRL semantics)."""
    ctrl = sim.ctrl
    ctrl.time_scale = 0.3
    with KukaRobot(sim.config(move_timeout_s=20)) as robot:
        t, done = _move_in_thread(robot, ctrl, "v")
        ctrl.stop_program()
        t.join(10)
        assert isinstance(done.get("e"), ControllerError)      # the client saw the program stop
        ctrl.start_program()
        wait_until(lambda: not ctrl.busy, 20, "the continued move to end")
        assert ctrl.history[-1]["outcome"] == "arrived" and ctrl.vars["SHAPESIL_ACK"] == 1


def test_a_restart_during_the_move_is_reported(sim):
    ctrl = sim.ctrl
    ctrl.time_scale = 0.3
    with KukaRobot(sim.config(move_timeout_s=20)) as robot:
        t, err = _move_in_thread(robot, ctrl, "view_01")
        ctrl.restart_program()                         # reset + start: ACK = REQ, STATE = 0
        t.join(10)
    assert isinstance(err.get("e"), MoveNotReached)
    assert "acknowledged with SHAPESIL_STATE = 0, not 2 (arrived): the program was restarted" in str(err["e"])


def test_another_client_writing_req_is_detected(sim):
    ctrl = sim.ctrl
    ctrl.time_scale = 0.3
    with KukaRobot(sim.config(move_timeout_s=20)) as robot:
        t, err = _move_in_thread(robot, ctrl, "view_00")
        ctrl.write("SHAPESIL_REQ", 77)                 # someone else
        t.join(10)
    assert isinstance(err.get("e"), ControllerError)
    assert "changed to 77 while the program was moving to view_00 (request 1): another client" in str(err["e"])


def test_a_request_still_running_from_an_earlier_client_is_waited_for_not_lost(sim):
    """The race of issue 12 at the client level: an earlier run left request n moving; the next client
    must wait for ACK = n before it writes its target, and both moves happen."""
    ctrl = sim.ctrl
    ctrl.time_scale = 0.3
    fields = {f"SHAPESIL_{k}": v for k, v in OTHER.items()}
    for name, v in fields.items():
        ctrl.write(name, v)
    ctrl.write("SHAPESIL_REQ", 1)                       # an interrupted earlier client's request
    wait_until(lambda: ctrl.vars["SHAPESIL_STATE"] == 1, 10, "the earlier move to start")
    with KukaRobot(sim.config(move_timeout_s=20)) as robot:
        res = robot.move_to(TARGET, "view_01")
    assert res.info["request"] == 2
    assert [(h["request"], h["outcome"]) for h in ctrl.history] == [(1, "arrived"), (2, "arrived")]
    assert pose_error(ctrl.history[0]["target"], e6pos_to_matrix(OTHER))[0] < 1e-6
    assert pose_error(res.reached.base_from_flange, e6pos_to_matrix(TARGET))[0] < 0.2


def test_the_request_number_wraps(sim):
    ctrl = sim.ctrl
    ctrl.write("SHAPESIL_REQ", REQ_MAX)
    ctrl.restart_program()                              # ACK = REQ: idle at the top
    with KukaRobot(sim.config()) as robot:
        assert robot.move_to(TARGET).info["request"] == 1


@pytest.mark.parametrize("setup,message", [
    (lambda c: c.stop_program(), r"the KRL program is stopped \(\$PRO_STATE1 = #P_STOP\)"),
    (lambda c: c.reset_program(), "selected but not started"),
    (lambda c: c.set_mode("#T2"), r"operating mode #T2 does not allow this capture \(allowed: #AUT, #EX"),
    (lambda c: c.system.update({"$STOPMESS": True}), r"a stop message is pending"),
    (lambda c: c.system.update({"$OV_PRO": 0}), r"program override is 0 %"),
    (lambda c: c.system.update({"$PRO_NAME1[]": "CELL"}), r"selected program is 'CELL', not SHAPESIL_SERVER"),
])
def test_not_ready_controller_is_refused_before_commanding(sim, setup, message):
    setup(sim.ctrl)
    with KukaRobot(sim.config()) as robot:
        with pytest.raises(ControllerError, match=message):
            robot.move_to(TARGET)
    assert "SHAPESIL_REQ" not in client_writes(sim.ctrl)


def test_manual_mode_can_be_allowed(sim):
    sim.ctrl.set_mode("#T1")
    with KukaRobot(sim.config(allowed_modes=("T1",))) as robot:
        robot.move_to(TARGET)


def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()   # nothing listens there now
    return port


def test_unreachable_gateway():
    port = free_port()
    robot = KukaRobot(RobotConfig(host="127.0.0.1", port=port, motion=MotionSettings(comm_timeout_s=2)))
    with pytest.raises(RobotConnectionError, match=rf"cannot reach the OpenOPC gateway at 127\.0\.0\.1:{port} .*refused"):
        robot.connect()


def test_unreachable_kukavarproxy():
    port = free_port()
    robot = KukaRobot(RobotConfig(host="127.0.0.1", port=port, protocol="kvp", motion=MotionSettings(comm_timeout_s=2)))
    with pytest.raises(RobotConnectionError, match=rf"cannot reach KukaVarProxy at 127\.0\.0\.1:{port} \(Connection "
                                                   r"refused\); is KukaVarProxy running"):
        robot.connect()


def test_a_pyro_server_that_is_not_a_gateway():
    import Pyro4

    daemon = Pyro4.Daemon(host="127.0.0.1", port=0)
    t = threading.Thread(target=daemon.requestLoop, daemon=True)
    t.start()
    try:
        port = int(daemon.locationStr.rsplit(":", 1)[1])
        with pytest.raises(RobotConnectionError, match="not an OpenOPC gateway"):
            KukaRobot(RobotConfig(host="127.0.0.1", port=port, motion=MotionSettings(comm_timeout_s=2))).connect()
    finally:
        daemon.shutdown()
        t.join(5)


def test_dropped_connection_during_a_move(sim):
    ctrl = sim.ctrl
    ctrl.inject("drop")
    with KukaRobot(sim.config()) as robot:
        with pytest.raises(RobotConnectionError, match="lost the connection to|cannot reach"):
            robot.move_to(TARGET)
        assert "may still be finishing" in robot.stop()
    # the program finishes the move and acknowledges it itself
    wait_until(lambda: ctrl.vars["SHAPESIL_ACK"] == 1, 5, "the move to finish")
    assert ctrl.vars["SHAPESIL_STATE"] == 2 and sim.server.dropped


def test_missing_items_are_named(sim):
    items = parse_items(["request=MY_REQ"])
    with pytest.raises(RobotError, match=r"no readable item\(s\) MY_REQ; is the shapesil_server KRL program"):
        KukaRobot(sim.config(items=items)).connect()


def test_opc_server_choice(opc):
    with pytest.raises(RobotError, match="OPC error while connecting to OPC server 'Other.Server'.*Cannot connect"):
        KukaRobot(opc.config(opc_server="Other.Server")).connect()
    r = KukaRobot(opc.config(opc_server="Shapesil.SimKRC.1")).connect()
    assert r.server_name == "Shapesil.SimKRC.1"
    r.close()


def test_renamed_items():
    """An OPC server that names the program's variables differently: --robot-item ROLE=NAME."""
    ctrl = SimController(time_scale=0.01, seed=2)
    gw = SimGateway(ctrl, aliases={"R1_REQ": "SHAPESIL_REQ", "R1_ACK": "SHAPESIL_ACK"}).start()
    try:
        gw.wait_ready()
        cfg = RobotConfig(host=gw.host, port=gw.port, motion=MotionSettings(move_timeout_s=3, poll_interval_s=0.01))
        with pytest.raises(RobotError, match=r"no readable item\(s\) SHAPESIL_REQ, SHAPESIL_ACK"):
            KukaRobot(cfg).connect()
        cfg.items = parse_items(["request=R1_REQ", "ack = R1_ACK"])
        with KukaRobot(cfg) as robot:
            pose = robot.current_pose()
            assert np.allclose(pose.base_from_flange, ctrl.pose_mm(), atol=1e-5)
            robot.move_to(TARGET)
        assert ctrl.vars["SHAPESIL_ACK"] == 1
    finally:
        gw.stop()
        ctrl.shutdown()


def test_parse_items_errors():
    assert parse_items(["state = MY_STATE"])["state"] == "MY_STATE"
    with pytest.raises(ShapesilError, match="unknown role 'flag'"):
        parse_items(["flag=X"])
    with pytest.raises(ShapesilError, match="expected ROLE=NAME"):
        parse_items(["request"])
    with pytest.raises(ShapesilError, match="no command flag any more: use request=NAME and ack=NAME"):
        parse_items(["command=MY_FLAG"])


@pytest.mark.parametrize("text,expected", [
    ("192.168.0.10", ("opc", "192.168.0.10", None)),
    ("192.168.0.10:7767", ("opc", "192.168.0.10", 7767)),
    ("opc://krc", ("opc", "krc", None)),
    ("kvp://krc:7001/", ("kvp", "krc", 7001)),
    ("KVP://[fe80::1]:7000", ("kvp", "fe80::1", 7000)),
])
def test_robot_addresses(text, expected):
    assert parse_robot_address(text) == expected


@pytest.mark.parametrize("text,message", [
    ("ur://arm", "unknown scheme ur://"), ("kvp://", "expected HOST"), ("h:99999", "not within 1..65535"),
    ("h:port", "expected HOST"),
])
def test_bad_robot_addresses(text, message):
    with pytest.raises(ShapesilError, match=message):
        parse_robot_address(text)


def test_default_ports():
    assert RobotConfig(protocol="opc").port == 7766 and RobotConfig(protocol="kvp").port == 7000


def test_pose_error_compares_rotations_not_angles():
    a = e6pos_to_matrix({"X": 0, "Y": 0, "Z": 0, "A": 179.9, "B": 0, "C": 180})
    b = e6pos_to_matrix({"X": 0, "Y": 0, "Z": 0, "A": -179.9, "B": 0, "C": -180})
    dt, da = pose_error(a, b)
    assert dt == 0 and da == pytest.approx(0.2, abs=1e-6)
    T = e6pos_to_matrix({"X": 1, "Y": 2, "Z": 3, "A": 30, "B": 89.9999, "C": 10})
    assert pose_error(e6pos_to_matrix(matrix_to_e6pos(T)), T)[1] < 1e-3


def test_units():
    assert mm_per_unit("m") == 1000 and mm_per_unit("mm") == 1
    with pytest.raises(ShapesilError, match="length unit 'inch'"):
        mm_per_unit("inch")


@pytest.mark.parametrize("fmt", [
    "{{E6POS: X {X:.1f}, Y {Y:.1f}, Z {Z:.1f}, A {A:.2f}, B {B:.2f}, C {C:.2f}}}",
    "{{E6POS: X {X:.9e}, Y {Y:.9e}, Z {Z:.9e}, A {A:.9e}, B {B:.9e}, C {C:.9e}, S 'B110', T 'B100011', "
    "E1 0.0, E2 0.0, E3 0.0, E4 0.0, E5 0.0, E6 0.0}}",
    "{{X {X},Y {Y},Z {Z},A {A},B {B},C {C},S 6,T 27}}",
])
def test_pos_act_strings_in_other_precisions_and_layouts(sim, fmt):
    ctrl = sim.ctrl
    ctrl.pos_act_string = lambda real_style="plain": fmt.format(**ctrl.pos_act_fields())
    with KukaRobot(sim.config()) as robot:
        res = robot.move_to(TARGET, "view_00")
    assert parse_e6pos(res.reached.text) == parse_e6pos(res.reached.text.strip())
    assert res.errors[0] < 0.3


def test_quoted_program_name_and_string_values_are_accepted():
    """KUKA's OPC servers relay values as KRL text: "SHAPESIL_SERVER" with its quotes, TRUE, 6.2E+02, #AUT."""
    s = Sim("opc-strings")
    try:
        import OpenOPC

        c = OpenOPC.open_client(s.server.host, s.server.port)
        c.connect("Shapesil.SimKRC.1")
        assert c.read("$PRO_NAME1[]")[0] == '"SHAPESIL_SERVER"'
        assert c.read("$STOPMESS")[0] == "FALSE" and c.read("$MODE_OP")[0] == "#AUT"
        assert c.read("SHAPESIL_VEL")[0] == "2.000000E+01"
        c.close()
        with KukaRobot(s.config()) as robot:
            st = robot.check_ready()
            assert st["pro_name"] == "SHAPESIL_SERVER" and st["mode"] == "AUT" and st["stopmess"] is False
            robot.move_to(TARGET)
    finally:
        s.stop()


# --- KukaVarProxy's habits -----------------------------------------------------------------------

def test_kvp_idle_drop_is_survived_by_reconnecting():
    s = Sim("kvp", idle_timeout_s=0.3)
    try:
        with KukaRobot(s.config()) as robot:
            robot.move_to(TARGET)
            wait_until(lambda: s.server.idle_drops >= 1, 5, "KukaVarProxy to drop the idle client")
            robot.move_to(OTHER)                      # reopens the connection once, transparently
            assert robot.transport.reconnects >= 1
    finally:
        s.stop()


def test_kvp_more_than_ten_clients():
    s = Sim("kvp")
    others = []
    try:
        for _ in range(10):
            others.append(socket.create_connection((s.server.host, s.server.port), timeout=2))
        wait_until(lambda: s.server.client_count == 10, 5, "ten clients")
        with pytest.raises(RobotConnectionError, match="lost the connection to KukaVarProxy.*the connection was closed.*"
                                                       "at most 10"):
            KukaRobot(s.config()).connect()
    finally:
        for o in others:
            o.close()
        s.stop()


def test_kvp_answer_longer_than_py_openshowvar_reads():
    s = Sim("kvp")
    try:
        s.ctrl.pos_act_string = lambda real_style="plain": "{E6POS: " + ", ".join(
            f"{k} {v:.40f}" for k, v in s.ctrl.pos_act_fields().items()) + "}"
        with pytest.raises(RobotError, match=r"reading \$POS_ACT is longer than the 256 bytes py-openshowvar reads"):
            KukaRobot(s.config()).connect()
    finally:
        s.stop()


def test_kvp_server_that_never_answers():
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(4)
    try:
        cfg = RobotConfig(host="127.0.0.1", port=listener.getsockname()[1], protocol="kvp",
                          motion=MotionSettings(comm_timeout_s=0.3))
        with pytest.raises(RobotConnectionError, match=r"KukaVarProxy at 127\.0\.0\.1:\d+ did not answer within 0\.3 s"):
            KukaRobot(cfg).connect()
    finally:
        listener.close()


def test_kvp_a_rejected_write_is_an_error(kvp):
    with KukaRobot(kvp.config()) as robot:
        with pytest.raises(RobotError, match=r"refused SHAPESIL_SEQ = 1\.500000 .*failure status"):
            robot.transport.write([("SHAPESIL_SEQ", (1.5, "REAL"))])   # an INT: SetVar fails
