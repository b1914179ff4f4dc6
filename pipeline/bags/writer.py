"""Writing ROS bags with `rosbags`' own writers (no ROS install): what the tests and `handeye bench
bag` build their bags with, and a way to hand handeye's synthetic data to ROS tools.

`BagWriter` writes one bag of any kind ("ros1" `.bag`, ROS 2 "sqlite3" or "mcap" folder) and builds
each message type handeye reads, in the ROS 1 or ROS 2 shape.  `write_robot_tf` writes a robot's
poses as a tf tree with intermediate and static frames: world -> base_link [static] -> shoulder ->
flange -> tool0 [static], the chain base_link -> tool0 being the given T_base_tcp.

Frames and units (docs/conventions.md): tf edges hold T_parent_child; metres; stamps ns.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.core import se3

T0_NS = 1_700_000_000 * 1_000_000_000          # bag clock origin (a 2023 epoch, as drivers stamp)
KINDS = ("ros1", "sqlite3", "mcap")


class BagWriter:
    """A bag of `kind` at `path` (a `.bag` file for ros1, a folder for ROS 2); `write(topic,
    msgtype, t_ns, msg)` with messages from this writer's builders."""

    def __init__(self, path, kind: str):
        from rosbags.typesys import Stores, get_typestore

        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}")
        self.kind, self.path = kind, Path(path)
        self.ros1 = kind == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.ts.types:     # the Noetic store lacks tf2_msgs
            from rosbags.typesys import get_types_from_msg

            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                                "tf2_msgs/msg/TFMessage"))
        self.types = self.ts.types
        self._conns = {}

    def __enter__(self):
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin, Writer as Writer2

        if self.ros1:
            self._w = Writer1(self.path)
        else:
            plugin = StoragePlugin.MCAP if self.kind == "mcap" else StoragePlugin.SQLITE3
            self._w = Writer2(self.path, version=9, storage_plugin=plugin)
        self._w.open()
        return self

    def __exit__(self, *exc):
        self._w.close()

    def declare(self, topic: str, msgtype: str):
        """The topic's connection (a topic that holds no message stays declared)."""
        if topic not in self._conns:
            self._conns[topic] = self._w.add_connection(topic, msgtype, typestore=self.ts)

    def write(self, topic: str, msgtype: str, t_ns: int, msg):
        self.declare(topic, msgtype)
        ser = self.ts.serialize_ros1 if self.ros1 else self.ts.serialize_cdr
        self._w.write(self._conns[topic], int(t_ns), ser(msg, msgtype))

    # ------------------------------------------------------------------------------ builders

    def header(self, t_ns: int, frame: str):
        T = self.types
        stamp = T["builtin_interfaces/msg/Time"](sec=int(t_ns // 1_000_000_000),
                                                 nanosec=int(t_ns % 1_000_000_000))
        if self.ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def image(self, t_ns: int, arr: np.ndarray, encoding: str, frame: str = "camera_optical"):
        arr = np.ascontiguousarray(arr)
        h, w = arr.shape[:2]
        return self.types["sensor_msgs/msg/Image"](
            header=self.header(t_ns, frame), height=h, width=w, encoding=encoding, is_bigendian=0,
            step=int(arr.strides[0]), data=arr.reshape(-1).view(np.uint8).copy())

    def compressed(self, t_ns: int, data: bytes, fmt: str = "jpeg", frame: str = "camera_optical"):
        return self.types["sensor_msgs/msg/CompressedImage"](
            header=self.header(t_ns, frame), format=fmt, data=np.frombuffer(data, np.uint8).copy())

    def camera_info(self, t_ns: int, camera, frame: str = "camera_optical"):
        T = self.types
        model = {"radtan5": "plumb_bob", "rational": "rational_polynomial",
                 "fisheye": "equidistant"}[camera.model]
        K = np.asarray(camera.K, float).reshape(-1)
        P = np.c_[np.asarray(camera.K, float), np.zeros(3)].reshape(-1)
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                    do_rectify=False)
        keys = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        vals = dict(zip(keys, (np.asarray(camera.dist, float), K, np.eye(3).reshape(-1), P)))
        return T["sensor_msgs/msg/CameraInfo"](
            header=self.header(t_ns, frame), height=camera.height, width=camera.width,
            distortion_model=model, binning_x=0, binning_y=0, roi=roi, **vals)

    def transform(self, t_ns: int, parent: str, child: str, T4: np.ndarray):
        T = self.types
        q = se3.quat_xyzw_from_T(T4)
        tr = T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=float(T4[0, 3]), y=float(T4[1, 3]),
                                                       z=float(T4[2, 3])),
            rotation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                       w=float(q[3])))
        return T["geometry_msgs/msg/TransformStamped"](header=self.header(t_ns, parent),
                                                       child_frame_id=child, transform=tr)

    def tf(self, transforms: list):
        return self.types["tf2_msgs/msg/TFMessage"](transforms=transforms)

    def pose(self, t_ns: int, frame: str, T4: np.ndarray):
        T = self.types
        q = se3.quat_xyzw_from_T(T4)
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(T4[0, 3]), y=float(T4[1, 3]),
                                                  z=float(T4[2, 3])),
            orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]),
                                                          z=float(q[2]), w=float(q[3])))
        return T["geometry_msgs/msg/PoseStamped"](header=self.header(t_ns, frame), pose=pose)


# ----------------------------------------------------------------------------- the robot's tf

T_WORLD_BASE = se3.T_from_rotvec([0.2, -0.1, 0.75], [0.0, 0.0, 0.3])        # static
T_FLANGE_TOOL = se3.T_from_rotvec([0.0, 0.0, 0.05], [0.0, 0.0, np.pi / 4])  # static


def _joint(P: np.ndarray) -> np.ndarray:
    """T_base_shoulder: a turn about the base z axis towards the tool (a moving intermediate frame)."""
    a = np.arctan2(P[..., 1, 3], P[..., 0, 3])
    rv = np.zeros(P.shape[:-2] + (3,))
    rv[..., 2] = a
    return se3.T_from_rotvec(np.zeros_like(rv) + [0.0, 0.0, 0.1], rv)


def write_robot_tf(w: BagWriter, t_ns, P):
    """/tf_static (world -> base_link, flange -> tool0) once, and /tf base_link -> shoulder ->
    flange at each stamp such that base_link -> tool0 is `P[i]` (T_base_tcp)."""
    t_ns = np.asarray(t_ns, np.int64)
    statics = [w.transform(int(t_ns[0]), "world", "base_link", T_WORLD_BASE),
               w.transform(int(t_ns[0]), "flange", "tool0", T_FLANGE_TOOL)]
    w.write("/tf_static", "tf2_msgs/msg/TFMessage", int(t_ns[0]), w.tf(statics))
    J = _joint(P)
    S = se3.inv(J) @ P @ se3.inv(T_FLANGE_TOOL)
    for t, j, s in zip(t_ns, J, S):
        w.write("/tf", "tf2_msgs/msg/TFMessage", int(t),
                w.tf([w.transform(int(t), "base_link", "shoulder", j),
                      w.transform(int(t), "shoulder", "flange", s)]))
