"""What a calibration reads from a bag: the topics and frames, the robot side, the camera frames.

Choices (config keys `image_topic`, `camera_pose_topic`, `robot_frames`, `robot_pose_topic`;
docs/bags.md): each is taken as given, else chosen where the bag leaves one sensible candidate,
else refused (exit 2) with the candidates listed.  The camera side: the only Image/CompressedImage
topic; in a bag without image topics, the only PoseStamped/TransformStamped topic that is not the
robot's.  The robot: the only (base, tool) pair the tf tree suggests
(pipeline.bags.tf.TfBuffer.robot_candidates) or the only pose topic that is not the camera's.  The
intrinsics: the CameraInfo topic beside the image topic (`.../camera_info` in its namespace or one
above) unless a camera file is given or `use_camera_info: false` asks for estimation.

Frames and units (docs/conventions.md): the robot side is `T_base_tcp` = the tf chain base ->
tool (or the pose topic's pose of its child/tool frame in its header frame); a camera pose topic
holds `T_cam_board` (the board's pose in the header frame, the camera's; read as `T_board_cam`
only where cheirality says so clearly, with a note); metres; times are header stamps in seconds,
the robot's on the tf clock, the camera's on the camera driver's.  Frames are read one at a time
(`detect_frames`): never all in memory.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline.bags import reader as rd
from pipeline.bags.images import camera_model, image_array
from pipeline.bags.paths import bag_path
from pipeline.bags.tf import TfBuffer, pose_row, rows_to_T, stamp_ns, transform_row
from pipeline.core import se3
from pipeline.core.errors import InputError
from pipeline.core.fileio import sha256_path
from pipeline.images.camera import CameraModel
from pipeline.poses.conventions import camera_direction_prior
from pipeline.poses.records import CameraPoses, PoseForm, RobotPoses


@dataclass
class BagScan:
    """One bag's small topics read and the choices made: `tf` (TfBuffer), the camera source (the
    image topic and its message count, or `camera_pose_topic` and its poses), the CameraInfo
    (topic and CameraModel, or None), the robot source (`robot_frames` or `robot_pose_topic`),
    `key` (the bag's sha256 and the choices)."""

    path: Path
    sha256: str
    image_topic: str | None
    image_count: int
    tf: TfBuffer | None
    info_topic: str | None = None
    camera: CameraModel | None = None
    robot_frames: tuple | None = None
    robot_pose_topic: str | None = None
    robot_pose: tuple | None = None           # (T_base_tcp (n,4,4) metres, t_s (n,)) of the topic
    camera_pose_topic: str | None = None
    camera_pose: tuple | None = None          # (T_cam_board (n,4,4), t_s (n,), names, notes)
    notes: list = field(default_factory=list)

    @property
    def key(self) -> list:
        return [self.sha256, self.image_topic, self.robot_frames, self.robot_pose_topic,
                self.camera_pose_topic]

    @property
    def camera_notes(self) -> list:
        return [] if self.camera_pose is None else list(self.camera_pose[3])

    @property
    def robot_what(self) -> str:
        if self.robot_frames is not None:
            return f"tf {self.robot_frames[0]} -> {self.robot_frames[1]}"
        return f"pose topic {self.robot_pose_topic}"


def _choose(kind: str, field_: str, candidates: list, given=None, option: str = ""):
    if given is not None:
        return given
    if len(candidates) == 1:
        return candidates[0]
    listed = ", ".join(map(str, candidates)) or "none"
    raise InputError(f"expected one {kind} in the bag, found {len(candidates)} ({listed}); "
                     f"name it with {option} (config key {field_})", field=field_)


def info_topic_for(image_topic: str, info_topics: list[str]) -> str | None:
    """The CameraInfo topic beside an image topic: `<ns>/camera_info` for the image topic's
    namespace or one above it (/cam/image_raw/compressed -> /cam/camera_info)."""
    parts = image_topic.strip("/").split("/")
    for k in range(len(parts) - 1, -1, -1):
        cand = "/" + "/".join(parts[:k] + ["camera_info"])
        if cand in info_topics:
            return cand
    return None


_SCANS: dict = {}


def scan(cfg) -> BagScan:
    """The bag's choices and small topics (memoised per bag file state and options: the robot
    and camera sides of one run share one pass)."""
    path = bag_path(cfg.bag)
    stat = [(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in
            ([path] if path.is_file() else sorted(path.iterdir()))]
    memo = (str(path), tuple(stat), cfg.image_topic, cfg.robot_frames, cfg.robot_pose_topic,
            cfg.camera_pose_topic, cfg.camera is None and cfg.use_camera_info)
    if memo not in _SCANS:
        _SCANS.clear()
        _SCANS[memo] = _scan(path, sha256_path(path), cfg)
    return _SCANS[memo]


def _scan(path: Path, sha: str, cfg) -> BagScan:
    with rd.Bag(path) as bag:
        topics = bag.topics
        s = BagScan(path, sha, None, 0, None)
        _choose_camera(bag, s, cfg)
        tf = TfBuffer()
        for name, mtype, _, msg in bag.messages([t for t in rd.TF_TOPICS if t in topics]):
            if mtype != rd.TF:
                raise InputError(f"topic '{name}' holds {mtype}, expected {rd.TF}",
                                 path=str(path), field="tf")
            tf.add(msg, name == "/tf_static")
        s.tf = tf.finish()
        _choose_robot(bag, s, cfg)
        if s.camera_pose_topic is not None:
            s.camera_pose = _camera_poses(bag, s.camera_pose_topic)
        elif cfg.camera is None and cfg.use_camera_info:
            _read_camera_info(bag, s)
    return s


def _choose_camera(bag, s: BagScan, cfg):
    """The camera source: the named image or camera pose topic; else the only image topic; in a
    bag without image topics, the only pose topic that is not the robot's."""
    if cfg.camera_pose_topic is not None and cfg.image_topic is not None:
        raise InputError("expected image_topic or camera_pose_topic, not both (one camera source)",
                         field="camera_pose_topic")
    images = bag.topics_of(*rd.IMAGE_TYPES)
    if cfg.camera_pose_topic is None and (images or cfg.image_topic is not None):
        s.image_topic = _choose("image topic", "image_topic", images, cfg.image_topic,
                                "--image-topic")
        s.image_count = bag.require(s.image_topic, rd.IMAGE_TYPES, "image_topic").count
        if s.image_count == 0:
            raise InputError(f"image topic '{s.image_topic}' holds no messages",
                             path=str(bag.path), field="image_topic")
        return
    if cfg.camera_pose_topic is not None:
        s.camera_pose_topic = bag.require(cfg.camera_pose_topic, rd.POSE_TYPES,
                                          "camera_pose_topic").name
        return
    cands = [t for t in bag.topics_of(*rd.POSE_TYPES) if t != cfg.robot_pose_topic]
    s.camera_pose_topic = _choose("camera source (an image topic, or a pose topic that is not "
                                  "the robot's)", "camera_pose_topic", cands, None,
                                  "--image-topic or --camera-pose-topic")
    s.notes.append(f"camera poses: {s.camera_pose_topic} (the bag has no image topic, and this "
                   "is its only pose topic that is not the robot's)")


def _choose_robot(bag, s: BagScan, cfg):
    if cfg.robot_frames is not None and cfg.robot_pose_topic is not None:
        raise InputError("expected robot_frames or robot_pose_topic, not both", field="robot_pose_topic")
    if cfg.robot_pose_topic is not None:
        if cfg.robot_pose_topic == s.camera_pose_topic:
            raise InputError(f"expected the camera and the robot poses on two topics, got "
                             f"{s.camera_pose_topic} for both", field="robot_pose_topic")
        s.robot_pose_topic = bag.require(cfg.robot_pose_topic, rd.POSE_TYPES, "robot_pose_topic").name
    elif cfg.robot_frames is not None:
        base, tool = cfg.robot_frames.split(":")
        s.tf.path(base, tool)                       # both frames present and connected
        s.robot_frames = (base, tool)
    else:
        cands = [f"{b}:{t}" for b, t in s.tf.robot_candidates()] + \
            [t for t in bag.topics_of(*rd.POSE_TYPES) if t != s.camera_pose_topic]
        pick = _choose("robot pose source (tf BASE:TOOL or a pose topic)", "robot_frames", cands,
                       None, "--robot-frames BASE:TOOL or --robot-pose-topic")
        if pick.startswith("/"):
            s.robot_pose_topic = pick
        else:
            s.robot_frames = tuple(pick.split(":"))
        s.notes.append(f"robot poses: {pick} (the only candidate in the bag)")
    if s.robot_pose_topic is not None:
        t, T_base_tcp, _ = _read_pose_topic(bag, s.robot_pose_topic, "robot_pose_topic")
        order = np.argsort(t, kind="stable")
        keep = np.r_[True, np.diff(t[order]) > 0]
        s.robot_pose = T_base_tcp[order][keep], t[order][keep]


def _read_pose_topic(bag, topic: str, role: str):
    """(header stamps s (n,), poses (n, 4, 4), stamps ns (n,)) of a pose topic, in bag order."""
    t, rows = [], []
    for _, mtype, _, msg in bag.messages([topic]):
        t.append(stamp_ns(msg))
        rows.append(pose_row(msg.pose) if mtype == rd.POSE_STAMPED else transform_row(msg.transform))
    if len(t) < 2:
        raise InputError(f"pose topic '{topic}' holds {len(t)} messages; expected a stream",
                         path=str(bag.path), field=role)
    t_ns = np.asarray(t, np.int64)
    return t_ns * 1e-9, rows_to_T(np.asarray(rows), f"topic '{topic}'"), t_ns


def _camera_poses(bag, topic: str):
    """(T_cam_board, t_s, names, notes) of a camera pose topic, every message in bag order (the
    pipeline drops repeated stamps with their reason).  The pose is the board in the header's
    (camera) frame; read inverted only where cheirality is decisive the other way round
    (pipeline.poses.conventions.camera_direction_prior)."""
    t_s, T, t_ns = _read_pose_topic(bag, topic, "camera_pose_topic")
    names, seen = [], {}
    for n in t_ns:
        name = frame_name(topic, int(n))
        seen[name] = seen.get(name, 0) + 1
        names.append(name if seen[name] == 1 else f"{name}_{seen[name]}")
    inverted, why = camera_direction_prior(T)
    notes = [f"camera pose topic {topic} read as T_cam_board ({why})"]
    if inverted:
        T = se3.inv(T)
        notes = [f"camera pose topic {topic} read as T_board_cam, inverted ({why})"]
    return T, t_s, names, notes


def _read_camera_info(bag, s: BagScan):
    infos = bag.topics_of(rd.CAMERA_INFO)
    topic = info_topic_for(s.image_topic, infos)
    if topic is None:
        raise InputError(f"image topic '{s.image_topic}' has no camera_info beside it (CameraInfo "
                         f"topics in the bag: {', '.join(infos) or 'none'}); give --camera "
                         "CAMERA.yaml, or --no-camera-info (use_camera_info: false) to estimate the "
                         "intrinsics",
                         path=str(bag.path), field="image_topic")
    for _, _, _, msg in bag.messages([topic]):
        s.camera = camera_model(msg, topic)
        break
    if s.camera is None:
        raise InputError(f"camera_info topic '{topic}' holds no messages", path=str(bag.path),
                         field="image_topic")
    s.info_topic = topic


# -------------------------------------------------------------------------------- robot side

def robot_series(s: BagScan):
    """The robot poses T_base_tcp as RobotPoses: the tf chain evaluated at its own stamps
    (every stamp of a dynamic edge on it), or the pose topic's poses."""
    if s.robot_pose is not None:
        T_base_tcp, t = s.robot_pose
    else:
        base, tool = s.robot_frames
        t = s.tf.stamps(base, tool)
        if len(t) < 2:
            raise InputError(f"the tf chain {base} -> {tool} has no moving (dynamic /tf) edge with "
                             "two transforms or more; expected the robot's base and tool frames",
                             path=str(s.path), field="robot_frames")
        T_base_tcp, keep, _ = s.tf.lookup(base, tool, t)
        T_base_tcp, t = T_base_tcp[keep], t[keep]
    return RobotPoses(T_base_tcp=T_base_tcp, t_s=t, source=str(s.path),
                      form=PoseForm.fixed(f"ROS bag ({s.robot_what})", "robot"))


def camera_series(s: BagScan):
    """The camera pose topic's T_cam_board as CameraPoses (named after topic and stamp, timed by
    the header stamps), for pipeline.run.inputs.camera_from_series."""
    T_cam_board, t, names, notes = s.camera_pose
    return CameraPoses(T_cam_board=T_cam_board, t_s=t, names=names, source=str(s.path),
                       form=PoseForm.fixed(f"ROS bag (pose topic {s.camera_pose_topic})", "camera",
                                           notes=notes))


# ------------------------------------------------------------------------------- camera frames

def frame_name(topic: str, t_ns: int) -> str:
    """A stable name for one frame: the topic and its stamp (camera_image_raw_12.033333333)."""
    return f"{topic.strip('/').replace('/', '_')}_{t_ns // 1_000_000_000}.{t_ns % 1_000_000_000:09d}"


def _detect_one(arr, why, board, name: str, sha: str, settings):
    from pipeline.images.detect_folder import detect_decoded
    from pipeline.images.detection import Detection

    if arr is None:
        return Detection.failure(name, why, sha256=sha)
    return detect_decoded(arr, board, name, settings, sha)


def detect_frames(s: BagScan, board, tick: Callable[[], None] = lambda: None):
    """[(Detection, t_s)] of every frame on the image topic, in bag order: each frame decoded,
    hashed and detected as it is read, then let go (pipeline.images.detect on the array);
    `tick()` after each frame."""
    from pipeline.images.detection import DetectorSettings

    settings = DetectorSettings()
    out, seen = [], {}
    with rd.Bag(s.path) as bag:
        for topic, mtype, t_ns, msg in bag.messages([s.image_topic]):
            stamp = stamp_ns(msg) or t_ns          # an unstamped frame: its receive time
            name = frame_name(topic, stamp)
            seen[name] = seen.get(name, 0) + 1
            if seen[name] > 1:
                name = f"{name}_{seen[name]}"
            sha = hashlib.sha256(np.asarray(msg.data, np.uint8).tobytes()).hexdigest()
            arr, why = image_array(msg, mtype, topic)
            out.append((_detect_one(arr, why, board, name, sha, settings), stamp * 1e-9))
            del arr, msg
            tick()
    return out
