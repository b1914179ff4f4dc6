"""The simulated UR controller: the script as a pure function, the wire format against a raw socket,
and the real ur_rtde client against the simulator running as a child process (127.0.0.2x:30004)."""

from __future__ import annotations

import signal
import socket
import struct
import time

import numpy as np

from pipeline.core import se3
from fixtures.rtde_sim import (OUTPUT_TYPES, SAFETY_PROTECTIVE_STOP, TYPE_FORMATS, Fault, Recipe,
                               Script, SimProcess, pack)


def test_script_dwells_on_waypoints_and_moves_smoothly():
    s = Script(dwell_s=0.5, move_s=1.0)
    for i, w in enumerate(s.waypoints[:3]):
        st = s.state_at(i * s.period_s + 0.25)
        assert np.allclose(se3.T_from_ur_pose(np.array(st.pose)), se3.T_from_ur_pose(np.array(w)),
                           atol=1e-12)
        assert st.speed == (0.0,) * 6 and st.safety == "normal"
    # Mid-move the twist matches a finite difference of the pose.
    t, h = 0.5 + 0.37, 1e-6
    T0 = se3.T_from_ur_pose(np.array(s.state_at(t - h).pose))
    T1 = se3.T_from_ur_pose(np.array(s.state_at(t + h).pose))
    v = (T1[:3, 3] - T0[:3, 3]) / (2 * h)
    w = se3.so3_log(T1[:3, :3] @ T0[:3, :3].T) / (2 * h)
    tw = np.array(s.state_at(t).speed)
    assert np.allclose(tw[:3], v, atol=1e-5) and np.allclose(tw[3:], w, atol=1e-5)
    assert np.linalg.norm(tw) > 0.01
    # Continuous at the end of a move.
    end = s.period_s
    assert np.allclose(s.state_at(end - 1e-9).pose, s.waypoints[1], atol=1e-6)


def test_protective_stop_halts_the_arm_and_resumes_where_it_stopped():
    base = Script(dwell_s=0.5, move_s=1.0)
    s = Script(dwell_s=0.5, move_s=1.0, faults=(Fault("protective_stop", 0.8, 2.0),))
    during = [s.state_at(t) for t in (0.8, 1.5, 2.79)]
    assert all(st.safety == "protective_stop" for st in during)
    assert all(st.safety_status_bits == SAFETY_PROTECTIVE_STOP for st in during)
    assert all(np.allclose(st.pose, base.state_at(0.8).pose, atol=1e-12) for st in during)
    assert all(st.speed == (0.0,) * 6 for st in during)
    after = s.state_at(3.1)
    assert after.safety == "normal"
    assert np.allclose(after.pose, base.state_at(1.1).pose, atol=1e-12)


def test_recipe_uses_urs_types_and_flags_unknown_names():
    r = Recipe(1, ["timestamp", "actual_TCP_pose", "safety_status_bits", "joint_mode",
                   "actual_tool_accelerometer", "actual_digital_input_bits", "robot_mode"])
    assert r.types == ["DOUBLE", "VECTOR6D", "UINT32", "VECTOR6INT32", "VECTOR3D", "UINT64", "INT32"]
    assert struct.calcsize(r.fmt) == 1 + 8 + 48 + 4 + 24 + 24 + 8 + 4
    assert not Recipe(1, ["timestamp", "no_such_output"]).ok
    assert set(OUTPUT_TYPES.values()) <= set(TYPE_FORMATS)


def _read_pkg(sock):
    head = b""
    while len(head) < 3:
        head += sock.recv(3 - len(head))
    size, cmd = struct.unpack(">HB", head)
    body = b""
    while len(body) < size - 3:
        body += sock.recv(size - 3 - len(body))
    return cmd, body


def test_wire_handshake_and_data_packages_follow_the_script():
    with SimProcess("127.0.0.21", version="e-series") as sim:
        with socket.create_connection(("127.0.0.21", 30004), timeout=5) as s:
            s.sendall(pack(ord("V"), struct.pack(">H", 2)))
            assert _read_pkg(s) == (ord("V"), b"\x01")
            s.sendall(pack(ord("v")))
            cmd, body = _read_pkg(s)
            assert cmd == ord("v") and struct.unpack(">IIII", body)[0] == 5
            # The client's form: frequency, then the names with a trailing comma.
            names = b"timestamp,actual_TCP_pose,safety_status_bits,"
            s.sendall(pack(ord("O"), struct.pack(">d", 500.0) + names))
            cmd, body = _read_pkg(s)
            assert body[0] == 1 and body[1:].decode() == "DOUBLE,VECTOR6D,UINT32"
            s.sendall(pack(ord("S")))
            assert _read_pkg(s) == (ord("S"), b"\x01")
            got = []
            for _ in range(50):
                cmd, body = _read_pkg(s)
                assert cmd == ord("U") and len(body) == 1 + 8 + 48 + 4
                rid, ts, *rest = struct.unpack(">Bd6dI", body)
                got.append((ts, rest[:6], rest[6]))
    script = Script()
    ts = np.array([g[0] for g in got])
    assert np.all(np.diff(ts) > 0)
    assert np.allclose(np.diff(ts), 0.002, atol=1e-9)
    for t, pose, bits in got:
        assert np.allclose(pose, script.state_at(t).pose, atol=1e-12) and bits == 1


def test_real_client_reads_every_variable_of_both_versions():
    import rtde_receive
    for host, version, rate in (("127.0.0.22", "e-series", 500.0), ("127.0.0.23", "cb3", 125.0)):
        with SimProcess(host, version=version):
            r = rtde_receive.RTDEReceiveInterface(host, -1.0, [])
            try:
                t0 = r.getTimestamp()
                time.sleep(0.3)
                t1 = r.getTimestamp()
                # Timestamps sit on the controller's tick grid of the version's default rate.
                assert abs(t1 * rate - round(t1 * rate)) < 1e-6 and t1 > t0
                assert r.getSafetyStatusBits() == 1 and r.getRobotMode() == 7
                assert r.getJointMode() == [253] * 6 and r.getSafetyMode() == 1
                assert r.getRuntimeState() == 2 and r.getActualToolAccelerometer() == [0.0] * 3
                ts, pose, ts2 = r.getTimestamp(), r.getActualTCPPose(), r.getTimestamp()
                if ts == ts2:
                    assert np.allclose(pose, Script().state_at(ts).pose, atol=1e-12)
            finally:
                r.disconnect()


def test_live_protective_stop_and_stall_by_signal():
    import rtde_receive
    with SimProcess("127.0.0.24") as sim:
        r = rtde_receive.RTDEReceiveInterface("127.0.0.24", -1.0,
                                              ["timestamp", "actual_TCP_pose", "safety_status_bits"])
        try:
            sim.signal(signal.SIGUSR2)
            deadline = time.time() + 3
            while r.getSafetyStatusBits() != SAFETY_PROTECTIVE_STOP and time.time() < deadline:
                time.sleep(0.01)
            assert r.getSafetyStatusBits() == SAFETY_PROTECTIVE_STOP
            p0 = r.getActualTCPPose()
            time.sleep(0.2)
            assert r.getActualTCPPose() == p0           # the arm is halted
            sim.signal(signal.SIGUSR2)
            sim.signal(signal.SIGUSR1)                  # stall: connected, nothing sent
            time.sleep(0.2)
            t_a = r.getTimestamp()
            time.sleep(0.3)
            assert r.getTimestamp() == t_a and r.isConnected()
            sim.signal(signal.SIGUSR1)
            time.sleep(0.2)
            assert r.getTimestamp() > t_a
            assert r.getSafetyStatusBits() == 1
        finally:
            r.disconnect()
