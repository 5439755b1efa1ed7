"""The simulated KukaVarProxy speaks KukaVarProxy's byte protocol: checked with raw sockets (bytes written
from the protocol description) and with the unmodified py-openshowvar client."""

from __future__ import annotations

import select
import socket
import struct
import time

import pytest
from polling import wait_until

from stages.sim.krl_controller import SimController
from stages.sim.kvp_server import SimKukaVarProxy


@pytest.fixture
def proxy():
    ctrl = SimController(time_scale=0.01)
    p = SimKukaVarProxy(ctrl, service_time_s=0.0).start()
    p.wait_ready()
    yield p
    p.stop()
    ctrl.shutdown()


def read_req(msg_id, name):
    n = name.encode()
    return struct.pack("!HHBH", msg_id, 3 + len(n), 0, len(n)) + n


def write_req(msg_id, name, value):
    n, v = name.encode(), value.encode()
    return struct.pack("!HHBH", msg_id, 5 + len(n) + len(v), 1, len(n)) + n + struct.pack("!H", len(v)) + v


def recv_reply(sock, timeout=5.0):
    """One reply, read by its length field (not py-openshowvar's single recv)."""
    sock.settimeout(timeout)
    head = b""
    while len(head) < 4:
        chunk = sock.recv(4 - len(head))
        if not chunk:
            return None
        head += chunk
    n = struct.unpack("!H", head[2:4])[0]
    body = b""
    while len(body) < n:
        body += sock.recv(n - len(body))
    return head + body


def parse(reply):
    msg_id, length, function, vlen = struct.unpack("!HHBH", reply[:7])
    return msg_id, length, function, reply[7:7 + vlen], reply[7 + vlen:]


def nothing_within(sock, seconds):
    """True if nothing arrives on ``sock`` for ``seconds`` (asserting an absence needs a bounded wait)."""
    r, _, _ = select.select([sock], [], [], seconds)
    return not r


def test_read_reply_layout(proxy):
    with socket.create_connection((proxy.host, proxy.port)) as s:
        s.sendall(read_req(4242, "SHAPESIL_VEL"))
        reply = recv_reply(s)
    msg_id, length, function, value, tail = parse(reply)
    assert msg_id == 4242 and function == 0 and value == b"20.000000" and tail == b"\x00\x01\x01"
    assert length == 1 + 2 + len(value) + 3 == len(reply) - 4          # the length counts the status bytes


def test_unknown_variable_is_an_empty_value_with_the_success_status(proxy):
    with socket.create_connection((proxy.host, proxy.port)) as s:
        s.sendall(read_req(7, "NO_SUCH_VARIABLE"))
        _, _, _, value, tail = parse(recv_reply(s))
    assert value == b"" and tail == b"\x00\x01\x01"


def test_writes_succeed_or_end_00_01_00(proxy):
    ctrl = proxy.controller
    with socket.create_connection((proxy.host, proxy.port)) as s:
        s.sendall(write_req(1, "SHAPESIL_X", "6.2E+02"))
        _, _, function, value, tail = parse(recv_reply(s))
        assert function == 1 and value == b"6.2E+02" and tail == b"\x00\x01\x01"
        assert ctrl.vars["SHAPESIL_X"] == 620.0
        for name, v in [("SHAPESIL_REQ", "1.5"), ("SHAPESIL_REQ", "TRUE"), ("NO_SUCH", "1"), ("$POS_ACT", "{X 0}"),
                        ("$OV_PRO", "50")]:
            s.sendall(write_req(2, name, v))
            _, _, _, value, tail = parse(recv_reply(s))
            assert tail == b"\x00\x01\x00" and value == v.encode(), name
    assert ctrl.vars["SHAPESIL_REQ"] == 0


def test_names_are_case_insensitive_and_members_readable(proxy):
    import py_openshowvar

    c = py_openshowvar.openshowvar(proxy.host, proxy.port)
    try:
        assert c.read("shapesil_vel", debug=False) == b"20.000000"
        x = float(c.read("$POS_ACT.X", debug=False))
        assert x == pytest.approx(proxy.controller.pos_act_fields()["X"], abs=1e-5)
        assert c.read("$POS_ACT", debug=False).startswith(b"{E6POS: X ")
        assert c.read("$MODE_OP", debug=False) == b"#AUT" and c.read("$STOPMESS", debug=False) == b"FALSE"
        assert c.read("$PRO_NAME1[]", debug=False) == b'"SHAPESIL_SERVER"'
        assert c.write("SHAPESIL_VEL", "35.5", debug=False) == b"35.5" and proxy.controller.vars["SHAPESIL_VEL"] == 35.5
        assert c.write("SHAPESIL_VEL", "fast", debug=False) is None
        assert c.read("PING", debug=False) == b"PONG"
    finally:
        c.close()


def test_a_request_split_across_segments_is_dropped(proxy):
    req = read_req(9, "SHAPESIL_VEL")
    with socket.create_connection((proxy.host, proxy.port)) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        before = proxy.chunks
        s.sendall(req[:6])
        wait_until(lambda: proxy.chunks == before + 1, 5, "the first segment to be read on its own")
        s.sendall(req[6:])
        wait_until(lambda: proxy.chunks == before + 2, 5, "the second segment")
        assert nothing_within(s, 0.3)                      # neither half is answered
        s.sendall(read_req(10, "SHAPESIL_VEL"))            # the connection still serves whole requests
        assert parse(recv_reply(s))[0] == 10
    assert [r[1] for r in proxy.requests] == ["PING", "SHAPESIL_VEL"]      # wait_ready's PING, then the whole one


def test_requests_in_one_segment_are_all_served(proxy):
    with socket.create_connection((proxy.host, proxy.port)) as s:
        s.sendall(read_req(1, "SHAPESIL_VEL") + write_req(2, "SHAPESIL_Y", "-3.5") + read_req(3, "SHAPESIL_Y"))
        replies = [parse(recv_reply(s)) for _ in range(3)]
    assert [r[0] for r in replies] == [1, 2, 3] and replies[2][3] == b"-3.500000"


def test_at_most_ten_clients(proxy):
    clients = [socket.create_connection((proxy.host, proxy.port)) for _ in range(10)]
    try:
        wait_until(lambda: proxy.client_count == 10, 5, "ten clients")
        with socket.create_connection((proxy.host, proxy.port)) as extra:
            extra.settimeout(5)
            assert extra.recv(16) == b""                  # accepted, then closed
        assert proxy.refused_clients == 1
        clients[0].sendall(read_req(1, "PING"))
        assert parse(recv_reply(clients[0]))[3] == b"PONG"
    finally:
        for c in clients:
            c.close()


def test_idle_clients_are_dropped():
    ctrl = SimController(time_scale=0.01)
    p = SimKukaVarProxy(ctrl, idle_timeout_s=0.2).start()
    try:
        with socket.create_connection((p.host, p.port)) as s:
            s.settimeout(10)
            assert s.recv(16) == b""                      # closed by the server after 0.2 s of silence
        assert p.idle_drops == 1
    finally:
        p.stop()
        ctrl.shutdown()


def test_requests_are_served_one_at_a_time():
    ctrl = SimController(time_scale=0.01)
    p = SimKukaVarProxy(ctrl, service_time_s=0.05).start()
    try:
        p.wait_ready()
        socks = [socket.create_connection((p.host, p.port)) for _ in range(4)]
        t0 = time.monotonic()
        for i, s in enumerate(socks):
            s.sendall(read_req(i, "SHAPESIL_VEL"))
        for s in socks:
            assert recv_reply(s) is not None
        assert time.monotonic() - t0 >= 4 * 0.05 * 0.95     # four requests, 50 ms each, never in parallel
        for s in socks:
            s.close()
    finally:
        p.stop()
        ctrl.shutdown()


def test_drop_and_restart(proxy):
    with socket.create_connection((proxy.host, proxy.port)) as s:
        proxy.drop()
        s.settimeout(5)
        # an accepted connection is closed (EOF); one still in the listener's backlog when the listener closes
        # is reset by the kernel (seen once under a loaded CI machine): both are the network going away
        try:
            assert s.recv(16) == b""
        except ConnectionResetError:
            pass
    wait_until(lambda: proxy._listener is None, 5, "the listener to close")
    with pytest.raises(OSError):
        socket.create_connection((proxy.host, proxy.port), timeout=1).close()
    proxy.restart()
    proxy.wait_ready()
