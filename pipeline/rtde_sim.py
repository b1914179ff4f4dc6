"""A simulated Universal Robots controller speaking RTDE protocol v2 on TCP port 30004.

Run it as a child process (the ur_rtde client holds the GIL while it waits for the first data
package, so a simulator in a thread of the client's process never runs):

    python -m pipeline.rtde_sim --host 127.0.0.2 --rate 500 [--script SCRIPT.yaml]
        [--version e-series|cb3|MAJOR.MINOR.BUGFIX.BUILD] [--clock-start UNIX_S] [--skew-ppm P]
        [--no-rt]     (by default it asks for SCHED_FIFO, like a real-time controller, where permitted)

It prints `listening HOST:PORT` on stdout once it accepts connections.

What it serves (see ../shared/spec/rtde.md): `V` (protocol version, accepted), `v` (controller
version `>IIII`), `O` (output recipe: `>d` frequency + comma-joined names; reply recipe id + UR's
real type names, or `NOT_FOUND` for unknown names), `S` (start), `P` (pause), then `U` data packages
`>B recipe_id` + values packed with UR's real types (the client decodes with its own table).

Frames and units: `actual_TCP_pose` is T_base_tcp as a UR pose `[x, y, z, rx, ry, rz]` (metres,
rotation vector, radians); `actual_TCP_speed` is `[vx, vy, vz, wx, wy, wz]` in the base frame (m/s,
rad/s). `timestamp` is the controller clock: seconds since controller start, exactly `k / rate`.

A script (YAML; all times are controller seconds, all keys optional):

    waypoints: [[x, y, z, rx, ry, rz], ...]     # UR poses of T_base_tcp; default: a varied tour
    dwell_s: 0.6          # rest at each waypoint
    move_s: 0.8           # then move to the next
    start_s: 1000.0       # motion time 0 (before it the arm rests at the first waypoint)
    loop: true            # false: stay at the last waypoint
    faults: [{kind: stall, at_s: 1002.0, duration_s: 1.0},
             {kind: protective_stop, at_s: 1004.0, duration_s: 1.5},   # or emergency_stop
             {kind: exit, at_s: 1010.0}]

The trajectory is scripted (stop-and-go between waypoints, a smooth quintic blend for each move);
`Script.state_at(t)` is the pure function the simulator streams, so tests can compare a recording
with the script at its own timestamps. Faults: scripted (`faults:` in the script, controller time)
or live by signal: SIGUSR1 toggles a stall (connection open, nothing sent), SIGUSR2 toggles a
protective stop (safety_status_bits, the arm halts). Kill and restart with the same `--clock-start`
to model a link or server restart with a continuous controller clock; without it the clock restarts
near `--uptime-s` like a rebooted controller.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from . import se3

PORT = 30004

# RTDE command bytes.
CMD_REQUEST_PROTOCOL_VERSION = ord("V")
CMD_GET_URCONTROL_VERSION = ord("v")
CMD_TEXT_MESSAGE = ord("M")
CMD_DATA_PACKAGE = ord("U")
CMD_CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
CMD_CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
CMD_CONTROL_PACKAGE_START = ord("S")
CMD_CONTROL_PACKAGE_PAUSE = ord("P")

# UR's RTDE type names -> struct format (big-endian applied when packing).
TYPE_FORMATS = {
    "BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
    "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I",
}

# Output variables with the types of UR's RTDE guide. The client decodes by its own built-in
# table, so a wrong width here would shift every later field.
_V6 = "VECTOR6D"
OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": _V6, "target_qd": _V6, "target_qdd": _V6, "target_current": _V6,
    "target_moment": _V6, "actual_q": _V6, "actual_qd": _V6, "actual_current": _V6,
    "actual_current_window": _V6, "joint_control_output": _V6, "actual_TCP_pose": _V6,
    "actual_TCP_speed": _V6, "actual_TCP_force": _V6, "target_TCP_pose": _V6,
    "target_TCP_speed": _V6, "joint_temperatures": _V6, "actual_joint_voltage": _V6,
    "payload_inertia": _V6, "ft_raw_wrench": _V6, "actual_current_as_torque": _V6,
    "actual_digital_input_bits": "UINT64", "actual_digital_output_bits": "UINT64",
    "actual_execution_time": "DOUBLE", "robot_mode": "INT32", "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32", "safety_status": "INT32", "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE", "runtime_state": "UINT32", "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D", "robot_status_bits": "UINT32", "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32", "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE", "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE", "io_current": "DOUBLE",
    "euromap67_input_bits": "UINT32", "euromap67_output_bits": "UINT32",
    "euromap67_24V_voltage": "DOUBLE", "euromap67_24V_current": "DOUBLE",
    "tool_mode": "UINT32", "tool_analog_input_types": "UINT32", "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE", "tool_output_voltage": "INT32", "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE", "tcp_force_scalar": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32", "output_bit_registers32_to_63": "UINT32",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "payload": "DOUBLE", "payload_cog": "VECTOR3D", "script_control_line": "UINT32",
    "joint_position_deviation_ratio": "DOUBLE", "collision_detection_ratio": "DOUBLE",
    "time_scale_source": "UINT32", "tool_output_mode": "UINT8",
    "tool_digital_output0_mode": "UINT8", "tool_digital_output1_mode": "UINT8",
}
for _i in range(48):
    OUTPUT_TYPES[f"output_int_register_{_i}"] = "INT32"
    OUTPUT_TYPES[f"output_double_register_{_i}"] = "DOUBLE"
    OUTPUT_TYPES[f"input_int_register_{_i}"] = "INT32"
    OUTPUT_TYPES[f"input_double_register_{_i}"] = "DOUBLE"
for _i in range(64, 128):
    OUTPUT_TYPES[f"output_bit_register_{_i}"] = "BOOL"
    OUTPUT_TYPES[f"input_bit_register_{_i}"] = "BOOL"

# safety_status_bits (UR): bit 0 normal mode, 2 protective stopped, 4 safeguard stopped,
# 5 system emergency stopped, 6 robot emergency stopped, 7 emergency stopped, 10 stopped due to safety.
SAFETY_NORMAL = 1 << 0
SAFETY_PROTECTIVE_STOP = (1 << 2) | (1 << 10)
SAFETY_EMERGENCY_STOP = (1 << 6) | (1 << 7) | (1 << 10)
SAFETY_MODE = {"normal": 1, "protective_stop": 3, "emergency_stop": 7}
SAFETY_BITS = {"normal": SAFETY_NORMAL, "protective_stop": SAFETY_PROTECTIVE_STOP,
               "emergency_stop": SAFETY_EMERGENCY_STOP}

VERSIONS = {"e-series": (5, 15, 0, 0), "cb3": (3, 15, 7, 0)}
DEFAULT_RATE = {"e-series": 500.0, "cb3": 125.0}

# A default stop-and-go tour with rotations about three independent axes, so a recording of it
# determines a hand-eye transform.
DEFAULT_WAYPOINTS = [
    [0.40, -0.10, 0.40, 3.10, 0.0, 0.0],
    [0.45, -0.05, 0.42, 2.90, 0.35, 0.10],
    [0.38, 0.05, 0.38, 2.95, -0.40, 0.20],
    [0.42, 0.10, 0.45, 2.80, 0.10, -0.45],
    [0.35, 0.00, 0.40, 3.05, 0.45, 0.35],
    [0.47, -0.12, 0.36, 2.70, -0.20, -0.30],
    [0.40, 0.08, 0.43, 3.00, 0.30, -0.25],
    [0.36, -0.08, 0.44, 2.85, -0.35, 0.40],
]


@dataclass(frozen=True)
class Fault:
    """A scripted fault in controller time: `stall` (nothing sent), `protective_stop` or
    `emergency_stop` (arm halts, safety bits set), `exit` (the process ends, like a crash)."""

    kind: str
    at_s: float
    duration_s: float = 0.0

    def __post_init__(self):
        if self.kind not in ("stall", "protective_stop", "emergency_stop", "exit"):
            raise ValueError(f"unknown fault kind {self.kind!r}")
        if self.duration_s < 0:
            raise ValueError("fault duration_s must be >= 0")

    def active(self, t: float) -> bool:
        return self.at_s <= t < self.at_s + self.duration_s


@dataclass(frozen=True)
class RobotState:
    """What the controller reports at one controller time."""

    timestamp: float
    pose: tuple            # UR pose of T_base_tcp
    speed: tuple           # base-frame twist [v; w]
    safety: str            # normal | protective_stop | emergency_stop

    @property
    def safety_status_bits(self) -> int:
        return SAFETY_BITS[self.safety]


def _quintic(s: float) -> tuple[float, float]:
    """Smooth 0->1 blend with zero speed and acceleration at both ends, and its derivative."""
    return s**3 * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2


@dataclass(frozen=True)
class Script:
    """Stop-and-go trajectory: dwell `dwell_s` at each waypoint, then move `move_s` to the next;
    loops over the waypoints. Controller time t maps to motion time by removing the time spent in
    protective or emergency stops (the arm halts and resumes where it stopped)."""

    waypoints: tuple = tuple(tuple(w) for w in DEFAULT_WAYPOINTS)
    dwell_s: float = 0.6
    move_s: float = 0.8
    start_s: float = 0.0        # motion time 0 is at this controller time
    loop: bool = True
    faults: tuple = ()
    _T: np.ndarray = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        if len(self.waypoints) < 1:
            raise ValueError("script needs at least one waypoint")
        if self.dwell_s < 0 or self.move_s <= 0:
            raise ValueError("dwell_s must be >= 0 and move_s > 0")
        T = se3.T_from_ur_pose(np.asarray(self.waypoints, dtype=float))
        object.__setattr__(self, "_T", T)
        # Relative rotation vector and translation of each move, precomputed for speed.
        n = len(self.waypoints)
        rel = []
        for i in range(n):
            j = (i + 1) % n
            w = se3.so3_log(T[i, :3, :3].T @ T[j, :3, :3])
            rel.append((w, T[j, :3, 3] - T[i, :3, 3]))
        object.__setattr__(self, "_rel", rel)

    @property
    def period_s(self) -> float:
        return self.dwell_s + self.move_s

    def stops(self, extra=()) -> list[tuple[float, float, str]]:
        out = [(f.at_s, f.at_s + f.duration_s, f.kind) for f in self.faults
               if f.kind in ("protective_stop", "emergency_stop")]
        return sorted(out + list(extra))

    def motion_time(self, t: float, extra_stops=()) -> tuple[float, str]:
        """Controller time -> (motion time, safety state)."""
        lost, safety = 0.0, "normal"
        for a, b, kind in self.stops(extra_stops):
            if t >= b:
                lost += b - a
            elif t >= a:
                lost += t - a
                safety = kind
        return t - self.start_s - lost, safety

    def pose_T_at_motion(self, m: float) -> tuple[np.ndarray, np.ndarray]:
        """Motion time -> (T_base_tcp, base-frame twist [v; w])."""
        n = len(self.waypoints)
        m = max(m, 0.0)
        seg = int(m // self.period_s)
        if not self.loop and seg >= n - 1:
            return self._T[n - 1].copy(), np.zeros(6)
        i = seg % n
        tau = m - seg * self.period_s
        if tau < self.dwell_s or n == 1:
            return self._T[i].copy(), np.zeros(6)
        s, ds = _quintic((tau - self.dwell_s) / self.move_s)
        ds /= self.move_s
        w, dp = self._rel[i]
        R0, p0 = self._T[i, :3, :3], self._T[i, :3, 3]
        T = np.eye(4)
        T[:3, :3] = R0 @ se3.so3_exp(s * w)
        T[:3, 3] = p0 + s * dp
        # R(s) = R0 exp(s w^): body rate w ds/dt, base rate R0 w ds/dt (w is fixed by exp(s w^)).
        twist = np.concatenate([dp * ds, R0 @ w * ds])
        return T, twist

    def state_at(self, t: float, extra_stops=()) -> RobotState:
        m, safety = self.motion_time(t, extra_stops)
        T, twist = self.pose_T_at_motion(m)
        if safety != "normal":
            twist = np.zeros(6)
        pose = tuple(float(v) for v in se3.ur_pose_from_T(T))
        return RobotState(float(t), pose, tuple(float(v) for v in twist), safety)

    def stalled(self, t: float) -> bool:
        return any(f.kind == "stall" and f.active(t) for f in self.faults)

    def exit_time(self) -> float | None:
        ts = [f.at_s for f in self.faults if f.kind == "exit"]
        return min(ts) if ts else None

    @staticmethod
    def from_mapping(d: dict) -> "Script":
        d = dict(d or {})
        faults = tuple(Fault(str(f["kind"]), float(f["at_s"]), float(f.get("duration_s", 0.0)))
                       for f in d.pop("faults", []) or [])
        wps = d.pop("waypoints", None)
        kw = {k: float(d[k]) for k in ("dwell_s", "move_s", "start_s") if k in d}
        if "loop" in d:
            kw["loop"] = bool(d["loop"])
        if wps is not None:
            kw["waypoints"] = tuple(tuple(float(v) for v in w) for w in wps)
        return Script(faults=faults, **kw)

    @staticmethod
    def load(path: str) -> "Script":
        import yaml
        with open(path, encoding="utf-8") as fh:
            return Script.from_mapping(yaml.safe_load(fh))


def parse_version(text: str) -> tuple[int, int, int, int]:
    if text in VERSIONS:
        return VERSIONS[text]
    parts = [int(p) for p in text.split(".")]
    return tuple((parts + [0, 0, 0, 0])[:4])


def pack(cmd: int, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", len(payload) + 3, cmd) + payload


class Recipe:
    """An output recipe: names -> packer of one `U` payload."""

    def __init__(self, recipe_id: int, names: list[str]):
        self.id = recipe_id
        self.names = names
        self.types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
        self.ok = "NOT_FOUND" not in self.types
        self.fmt = ">B" + "".join(TYPE_FORMATS[t] for t in self.types) if self.ok else None

    def payload(self, values: dict) -> bytes:
        flat = [self.id]
        for n, t in zip(self.names, self.types):
            v = values.get(n)
            if v is None:
                v = _default_value(t)
            if isinstance(v, (tuple, list)):
                flat.extend(v)
            else:
                flat.append(v)
        return struct.pack(self.fmt, *flat)


def _default_value(t: str):
    if t.startswith("VECTOR"):
        n = 3 if "3" in t else 6
        return (0,) * n if "INT" in t else (0.0,) * n
    return {"BOOL": False, "DOUBLE": 0.0}.get(t, 0)


class Controller:
    """The simulated controller: clock, script, live faults, and the RTDE server."""

    def __init__(self, host: str, rate: float, script: Script, version=(5, 15, 0, 0),
                 clock_start: float | None = None, uptime_s: float = 1000.0, skew_ppm: float = 0.0,
                 port: int = PORT):
        self.host, self.port, self.rate, self.script = host, port, float(rate), script
        self.version = tuple(version)
        self.clock_start = time.time() - uptime_s if clock_start is None else float(clock_start)
        self.skew = 1.0 + skew_ppm * 1e-6
        self.live_stall = False
        self.live_stops: list[tuple[float, float, str]] = []
        self._stop_open: float | None = None
        self._lock = threading.Lock()
        self.stopping = threading.Event()

    # --- clock
    def now(self) -> float:
        return (time.time() - self.clock_start) * self.skew

    def tick_now(self) -> int:
        return math.floor(self.now() * self.rate)

    def host_time_of_tick(self, k: int) -> float:
        return self.clock_start + (k / self.rate) / self.skew

    # --- live faults
    def toggle_stall(self, *_):
        self.live_stall = not self.live_stall

    def toggle_protective_stop(self, *_):
        with self._lock:
            t = self.now()
            if self._stop_open is None:
                self._stop_open = t
            else:
                self.live_stops.append((self._stop_open, t, "protective_stop"))
                self._stop_open = None

    def extra_stops(self):
        with self._lock:
            stops = list(self.live_stops)
            if self._stop_open is not None:
                stops.append((self._stop_open, float("inf"), "protective_stop"))
        return stops

    def values_at(self, k: int) -> dict:
        t = k / self.rate
        st = self.script.state_at(t, self.extra_stops())
        return {
            "timestamp": t, "actual_TCP_pose": st.pose, "target_TCP_pose": st.pose,
            "actual_TCP_speed": st.speed, "target_TCP_speed": st.speed,
            "safety_status_bits": st.safety_status_bits, "safety_mode": SAFETY_MODE[st.safety],
            "safety_status": SAFETY_MODE[st.safety], "robot_mode": 7, "runtime_state": 2,
            "speed_scaling": 1.0, "target_speed_fraction": 1.0, "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0, "joint_mode": (253,) * 6, "robot_status_bits": 3,
            "actual_execution_time": 0.1,
        }

    # --- server
    def serve(self):
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((self.host, self.port))
        srv.listen(8)
        srv.settimeout(0.05)
        print(f"listening {self.host}:{self.port}", flush=True)
        exit_at = self.script.exit_time()
        while not self.stopping.is_set():
            if exit_at is not None and self.now() >= exit_at:
                break
            try:
                conn, _ = srv.accept()
            except socket.timeout:
                continue
            threading.Thread(target=self._session, args=(conn,), daemon=True).start()
        srv.close()

    def _session(self, conn: socket.socket):
        # Signals go to the main thread, which runs the Python handlers at once.
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR1, signal.SIGUSR2, signal.SIGTERM})
        conn.settimeout(None)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        buf = b""
        recipe: Recipe | None = None
        streaming = False
        period = 1.0
        next_k = None
        try:
            while not self.stopping.is_set():
                if not streaming or _readable(conn):
                    chunk = conn.recv(65536)
                    if not chunk:
                        return
                    buf += chunk
                while len(buf) >= 3:
                    size, cmd = struct.unpack(">HB", buf[:3])
                    if size < 3 or len(buf) < size:
                        break
                    payload, buf = buf[3:size], buf[size:]
                    if cmd == CMD_REQUEST_PROTOCOL_VERSION:
                        conn.sendall(pack(cmd, struct.pack(">B", 1)))
                    elif cmd == CMD_GET_URCONTROL_VERSION:
                        conn.sendall(pack(cmd, struct.pack(">IIII", *self.version)))
                    elif cmd == CMD_CONTROL_PACKAGE_SETUP_OUTPUTS:
                        freq = struct.unpack(">d", payload[:8])[0]
                        names = [n for n in payload[8:].decode("ascii").split(",") if n]
                        recipe = Recipe(1, names)
                        rid = 1 if recipe.ok else 0
                        conn.sendall(pack(cmd, struct.pack(">B", rid)
                                          + ",".join(recipe.types).encode("ascii")))
                        freq = self.rate if freq <= 0 else min(freq, self.rate)
                        period = self.rate / freq
                    elif cmd == CMD_CONTROL_PACKAGE_SETUP_INPUTS:
                        n = payload.decode("ascii").split(",")
                        conn.sendall(pack(cmd, struct.pack(">B", 0)
                                          + ",".join("NOT_FOUND" for _ in n).encode("ascii")))
                    elif cmd == CMD_CONTROL_PACKAGE_START:
                        ok = recipe is not None and recipe.ok
                        conn.sendall(pack(cmd, struct.pack(">B", 1 if ok else 0)))
                        if ok:
                            streaming = True
                            next_k = self.tick_now() + 1
                    elif cmd == CMD_CONTROL_PACKAGE_PAUSE:
                        conn.sendall(pack(cmd, struct.pack(">B", 1)))
                        streaming = False
                    # Anything else (inputs 'U', text messages) is ignored, as the controller does.
                if streaming:
                    next_k = self._stream_due(conn, recipe, next_k, period)
        except (OSError, ConnectionError):
            pass
        finally:
            try:
                conn.close()
            except OSError:
                pass

    def _stream_due(self, conn, recipe: Recipe, next_k: int, period: float) -> int:
        """Send the package due at tick `next_k` if its time has come; sleep briefly otherwise.
        Late ticks (this process was starved; a real controller never is) are sent 0.7 ms apart so
        the client still sees each; after a stall the stream resumes at the present."""
        k_now = self.tick_now()
        if k_now < next_k:
            wait = self.host_time_of_tick(next_k) - time.time()
            time.sleep(min(max(wait, 0.0), 0.002))
            return next_k
        if k_now - next_k > self.rate:
            next_k = k_now      # more than a second behind (the simulator was starved): skip ahead
        t = next_k / self.rate
        if not (self.live_stall or self.script.stalled(t)):
            conn.sendall(pack(CMD_DATA_PACKAGE, recipe.payload(self.values_at(next_k))))
            if k_now > next_k:
                time.sleep(0.0007)   # let the client read each late package on its own
        step = max(1, int(round(period)))
        return next_k + step


def _readable(conn: socket.socket) -> bool:
    import select
    r, _, _ = select.select([conn], [], [], 0)
    return bool(r)


def _raise_priority(rt: bool = True):
    """A controller is a real-time system. Where permitted, this light process (a few % CPU; it
    sleeps between packages) runs SCHED_FIFO at a low real-time priority, else at nice -10, so a
    loaded host does not starve the stream. Refused silently where not permitted."""
    if rt:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
            return
        except (OSError, AttributeError):
            pass
    try:
        os.nice(-10)
    except (OSError, AttributeError):
        pass


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.rtde_sim", description=__doc__.split("\n")[0])
    ap.add_argument("--host", default="127.0.0.2")
    ap.add_argument("--port", type=int, default=PORT)
    ap.add_argument("--rate", type=float, default=None, help="controller rate, Hz (500 e-Series, 125 CB3)")
    ap.add_argument("--version", default="e-series", help="e-series | cb3 | MAJOR.MINOR.BUGFIX.BUILD")
    ap.add_argument("--script", default=None, help="YAML trajectory and faults")
    ap.add_argument("--clock-start", type=float, default=None,
                    help="host UNIX time at controller time 0 (keep it across restarts)")
    ap.add_argument("--uptime-s", type=float, default=1000.0)
    ap.add_argument("--skew-ppm", type=float, default=0.0)
    ap.add_argument("--no-rt", action="store_true", help="do not ask for real-time scheduling")
    a = ap.parse_args(argv)
    version = parse_version(a.version)
    rate = a.rate or (DEFAULT_RATE["cb3"] if version[0] <= 3 else DEFAULT_RATE["e-series"])
    script = Script.load(a.script) if a.script else Script()
    ctl = Controller(a.host, rate, script, version, a.clock_start, a.uptime_s, a.skew_ppm, a.port)
    _raise_priority(not a.no_rt)
    signal.signal(signal.SIGUSR1, ctl.toggle_stall)
    signal.signal(signal.SIGUSR2, ctl.toggle_protective_stop)
    signal.signal(signal.SIGTERM, lambda *_: ctl.stopping.set())
    try:
        ctl.serve()
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        print(f"rtde_sim: {exc}", file=sys.stderr)
        return 1
    return 0


# ------------------------------------------------------------------------ helper for tests/tools

class SimProcess:
    """Run the simulator as a child process; `with SimProcess("127.0.0.5") as sim: ...`."""

    def __init__(self, host: str, rate: float | None = None, script: str | None = None,
                 version: str = "e-series", clock_start: float | None = None, extra=(),
                 ready_timeout_s: float = 10.0):
        self.host, self.rate, self.script, self.version = host, rate, script, version
        self.clock_start = clock_start
        self.extra, self.ready_timeout_s = list(extra), ready_timeout_s
        self.proc = None

    def start(self) -> "SimProcess":
        import subprocess
        cmd = [sys.executable, "-m", "pipeline.rtde_sim", "--host", self.host, "--version", self.version]
        if self.rate:
            cmd += ["--rate", str(self.rate)]
        if self.script:
            cmd += ["--script", str(self.script)]
        if self.clock_start is not None:
            cmd += ["--clock-start", repr(self.clock_start)]
        cmd += self.extra
        from pathlib import Path
        root = str(Path(__file__).resolve().parents[1])
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=root,
                                     text=True)
        deadline = time.monotonic() + self.ready_timeout_s
        import select
        while time.monotonic() < deadline:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.1)
            if r:
                line = self.proc.stdout.readline()
                if line.startswith("listening"):
                    self.started_at = time.time()
                    return self
                if line == "":
                    break
            if self.proc.poll() is not None:
                break
        err = self.proc.stderr.read() if self.proc.poll() is not None else ""
        self.kill()
        raise RuntimeError(f"simulator on {self.host} did not start: {err.strip()}")

    def signal(self, sig):
        self.proc.send_signal(sig)

    def kill(self):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
        if self.proc is not None:
            self.proc.wait(timeout=5)
            for s in (self.proc.stdout, self.proc.stderr):
                try:
                    s.close()
                except Exception:
                    pass

    def __enter__(self):
        return self.start() if self.proc is None else self

    def __exit__(self, *exc):
        self.kill()


if __name__ == "__main__":
    sys.exit(main())
