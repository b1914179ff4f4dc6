"""Ready-to-use forms of X for the tools an integrator already runs, written beside the result.

X is `T_parent_child` with the camera's optical frame as the child: `T_tcp_cam` (eye-in-hand,
parent the robot's tool frame) or `T_base_cam` (eye-to-hand, parent the robot's base frame).  Every
form below states that same transform (metres, unit quaternion x, y, z, w, or a rotation vector in
radians), with frame names from the config's `frames` (defaults `base_link`, `tool0`,
`camera_color_optical_frame`):

- a ROS 2 `static_transform_publisher` command line, and the same node in a ROS 2 Python launch file;
- a MoveIt-calibration-style ROS launch file (XML, `args="x y z qx qy qz qw parent child"`);
- an easy_handeye-compatible YAML (`eye_on_hand`, frame names, `transformation: {x..qw}`);
- URScript: `set_tcp(p[...])` eye-in-hand; eye-to-hand the camera pose in the base frame, with a
  `pose_trans` example that takes a pose seen by the camera into the base frame.

Numbers are printed with 12 decimals, so each form parses back to X within 1e-9 (tested by
`parse_*` below, which read each form back).
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from pipeline.core import se3
from pipeline.core.errors import InputError
from pipeline.core.fileio import write_text_atomic
from pipeline.core.setup import Setup

DIGITS = 12
FRAME_PATTERN = r"[A-Za-z_][A-Za-z0-9_/]{0,99}"


@dataclass(frozen=True)
class Frames:
    """The names the integrator's tf tree uses (ROS frame ids)."""

    base: str = "base_link"
    tool: str = "tool0"
    camera: str = "camera_color_optical_frame"

    def __post_init__(self):
        for k in ("base", "tool", "camera"):
            v = getattr(self, k)
            if not isinstance(v, str) or not re.fullmatch(FRAME_PATTERN, v):
                raise InputError(f"expected a frame name (letters, digits, _ and /), got {v!r}",
                                 field=f"frames.{k}")

    @classmethod
    def from_mapping(cls, data: dict | None) -> "Frames":
        d = {k: v for k, v in (data or {}).items() if v is not None}
        return cls(**d)

    def parent_child(self, setup: Setup | str) -> tuple[str, str]:
        """(parent, child) of X in the tf tree."""
        return (self.tool if Setup.parse(setup) is Setup.EYE_IN_HAND else self.base), self.camera

    def as_dict(self) -> dict:
        return {"base": self.base, "tool": self.tool, "camera": self.camera}


def _num(v: float) -> str:
    text = f"{float(v):.{DIGITS}f}".rstrip("0")
    text = text + "0" if text.endswith(".") else text
    return "0.0" if text in ("-0.0", "0.0") else text


def _xyz_q(X: np.ndarray) -> tuple[list[str], list[str]]:
    X = np.asarray(X, float)
    return [_num(v) for v in X[:3, 3]], [_num(v) for v in se3.quat_xyzw_from_T(X)]


# ------------------------------------------------------------------------------------ the forms

def ros2_static_transform(X, setup: Setup | str, frames: Frames) -> str:
    """The whole `ros2 run tf2_ros static_transform_publisher ...` command line (named options)."""
    parent, child = frames.parent_child(setup)
    t, q = _xyz_q(X)
    opts = [f"--{k} {v}" for k, v in zip(("x", "y", "z", "qx", "qy", "qz", "qw"), t + q)]
    return ("ros2 run tf2_ros static_transform_publisher " + " ".join(opts)
            + f" --frame-id {parent} --child-frame-id {child}")


def ros2_launch(X, setup: Setup | str, frames: Frames, name: str) -> str:
    """A ROS 2 Python launch file publishing X as a static transform."""
    parent, child = frames.parent_child(setup)
    t, q = _xyz_q(X)
    args = []
    for k, v in zip(("x", "y", "z", "qx", "qy", "qz", "qw"), t + q):
        args += [f'"--{k}"', f'"{v}"']
    args += ['"--frame-id"', f'"{parent}"', '"--child-frame-id"', f'"{child}"']
    node = re.sub(r"[^A-Za-z0-9_]", "_", f"handeye_{name}")
    lines = [f"# {_what(setup, parent, child)}",
             "from launch import LaunchDescription",
             "from launch_ros.actions import Node", "", "",
             "def generate_launch_description():",
             "    return LaunchDescription([",
             "        Node(package=\"tf2_ros\", executable=\"static_transform_publisher\",",
             f"             name=\"{node}\",",
             "             arguments=[" + ", ".join(args[:6]) + ",",
             "                        " + ", ".join(args[6:14]) + ",",
             "                        " + ", ".join(args[14:]) + "]),",
             "    ])", ""]
    return "\n".join(lines)


def moveit_launch(X, setup: Setup | str, frames: Frames) -> str:
    """The launch file MoveIt's calibration plugin exports: one static_transform_publisher with
    `args="x y z qx qy qz qw parent child"`, and the URDF xyz / rpy in a comment."""
    parent, child = frames.parent_child(setup)
    t, q = _xyz_q(X)
    rpy = se3.rpy_from_so3(np.asarray(X, float)[:3, :3])
    return "\n".join([
        "<launch>",
        f"  <!-- {_what(setup, parent, child)} -->",
        "  <!-- The rpy below is extrinsic x, y, z (roll, pitch, yaw), as in a URDF <origin>. -->",
        f"  <!-- xyz=\"{' '.join(t)}\" rpy=\"{' '.join(_num(v) for v in rpy)}\" -->",
        "  <node pkg=\"tf2_ros\" type=\"static_transform_publisher\" name=\"camera_link_broadcaster\"",
        f"        args=\"{' '.join(t + q)} {parent} {child}\" />",
        "</launch>", ""])


def easy_handeye_yaml(X, setup: Setup | str, frames: Frames) -> str:
    """The calibration file easy_handeye saves and its publisher reads."""
    t, q = _xyz_q(X)
    eih = Setup.parse(setup) is Setup.EYE_IN_HAND
    lines = [f"# {_what(setup, *frames.parent_child(setup))}",
             f"eye_on_hand: {'true' if eih else 'false'}",
             f"robot_base_frame: {frames.base}"]
    if eih:
        lines.append(f"robot_effector_frame: {frames.tool}")
    lines += [f"tracking_base_frame: {frames.camera}", "transformation:"]
    lines += [f"  {k}: {v}" for k, v in zip(("x", "y", "z", "qx", "qy", "qz", "qw"), t + q)]
    return "\n".join(lines) + "\n"


def ur_pose_literal(X) -> str:
    X = np.asarray(X, float)
    return "p[" + ", ".join(_num(v) for v in se3.ur_pose_from_T(X)) + "]"


def urscript_line(X, setup: Setup | str) -> str:
    """The one URScript line pinned in the result: `set_tcp(p[...])` eye-in-hand; eye-to-hand the
    camera pose in the base frame, named, as `pose_trans` takes it."""
    if Setup.parse(setup) is Setup.EYE_IN_HAND:
        return f"set_tcp({ur_pose_literal(X)})"
    return f"T_base_cam = {ur_pose_literal(X)}"


def urscript(X, setup: Setup | str, frames: Frames) -> str:
    """A short URScript file around the pinned line, with what it assumes."""
    line = urscript_line(X, setup)
    if Setup.parse(setup) is Setup.EYE_IN_HAND:
        body = ["# X = T_tcp_cam: the camera optical frame in the tool frame the robot reported.",
                "# set_tcp takes it relative to the flange: this is right when the poses were",
                "# logged with a zero TCP (tool0). With a TCP offset T_flange_tcp configured, use",
                "# set_tcp(pose_trans(T_flange_tcp, <the pose below>)).",
                line,
                "# now get_actual_tcp_pose() is the camera's pose in the base frame"]
    else:
        body = ["# X = T_base_cam: the fixed camera's optical frame in the robot base frame.",
                line,
                "# a pose p_cam seen by the camera (e.g. a detected part), in the base frame:",
                "# p_base = pose_trans(T_base_cam, p_cam)"]
    return "\n".join(body) + "\n"


def _what(setup: Setup | str, parent: str, child: str) -> str:
    setup = Setup.parse(setup)
    return f"handeye {setup}: X = {setup.unknown_name}, published as {parent} -> {child}"


# ------------------------------------------------------------------------------------ all of them

FILES = {"ros2_static_transform": "ros2_static_transform.sh", "ros2_launch": "launch.py",
         "moveit_launch": "moveit.launch", "easy_handeye": "easy_handeye.yaml",
         "urscript": "urscript.script"}


def integration_texts(X, setup: Setup | str, frames: Frames, name: str) -> dict:
    """{form: text} of every ready-to-use form."""
    return {"ros2_static_transform": ros2_static_transform(X, setup, frames) + "\n",
            "ros2_launch": ros2_launch(X, setup, frames, name),
            "moveit_launch": moveit_launch(X, setup, frames),
            "easy_handeye": easy_handeye_yaml(X, setup, frames),
            "urscript": urscript(X, setup, frames)}


def integration_block(X, setup: Setup | str, frames: Frames, result_path: Path) -> dict:
    """The result's `integration` block: the two pinned lines, the frames, the files' names."""
    parent, child = frames.parent_child(setup)
    return {"ros2_static_transform": ros2_static_transform(X, setup, frames),
            "urscript": urscript_line(X, setup),
            "frames": {**frames.as_dict(), "parent": parent, "child": child},
            "files": {k: file_name(result_path, k) for k in FILES}}


def file_name(result_path: Path, form: str) -> str:
    """`<result stem>.<form file>` beside the result (handeye.launch.py, ...)."""
    return f"{Path(result_path).stem}.{FILES[form]}"


def write_integration(X, setup: Setup | str, frames: Frames, name: str, result_path: Path) -> list[Path]:
    """Every form into its file beside the result (atomically); returns the paths."""
    out = []
    for form, text in integration_texts(X, setup, frames, name).items():
        out.append(write_text_atomic(Path(result_path).parent / file_name(result_path, form), text,
                                     fsync=False))
    return out


# ------------------------------------------------------------------------------------ reading back

def _T(t, q) -> np.ndarray:
    return se3.T_from_quat_xyzw(np.asarray(t, float), np.asarray(q, float))


def parse_ros2_command(text: str) -> tuple[np.ndarray, str, str]:
    """(T_parent_child, parent, child) from a static_transform_publisher command line."""
    opts = dict(re.findall(r"--([a-z-]+)\s+(\S+)", text))
    T = _T([opts[k] for k in ("x", "y", "z")], [opts[k] for k in ("qx", "qy", "qz", "qw")])
    return T, opts["frame-id"], opts["child-frame-id"]


def parse_ros2_launch(text: str) -> tuple[np.ndarray, str, str]:
    args = re.findall(r'"([^"]*)"', text[text.index("arguments"):])
    return parse_ros2_command(" ".join(args))


def parse_moveit_launch(text: str) -> tuple[np.ndarray, str, str]:
    node = ET.fromstring(text).find("node")
    a = node.get("args").split()
    return _T(a[0:3], a[3:7]), a[7], a[8]


def parse_easy_handeye(text: str) -> tuple[np.ndarray, dict]:
    d = yaml.safe_load(text)
    tr = d["transformation"]
    return _T([tr[k] for k in "xyz"], [tr[k] for k in ("qx", "qy", "qz", "qw")]), d


def parse_urscript(text: str) -> np.ndarray:
    m = re.search(r"p\[[^\]]*\]", text)
    return se3.T_from_ur_pose_string(m.group(0))
