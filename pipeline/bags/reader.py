"""Open a ROS bag and stream its messages; what a bag holds (topics, counts, rates, the tf tree).

A bag is a ROS 1 `.bag` file or a ROS 2 recording folder (`metadata.yaml` beside sqlite3 `.db3` or
`.mcap` files; the storage file itself is accepted too and means its folder).  Messages are
deserialized with the definitions the bag embeds (ROS 2 bags without them: the Humble type store).
Whatever the library raises for a damaged or unreadable bag becomes one `InputError` naming the
bag (exit 2); a message type handeye does not read is refused naming the topic and its type.

Times: `t_ns` is the bag's receive time (ns); headers carry the stamp the driver gave (ns here,
seconds where the pipeline takes them).
"""

from __future__ import annotations

import contextlib
import sqlite3
import struct
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.bags.paths import bag_path
from pipeline.bags.tf import TfBuffer
from pipeline.core.errors import InputError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF = "tf2_msgs/msg/TFMessage"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
IMAGE_TYPES = (IMAGE, COMPRESSED)
POSE_TYPES = (POSE_STAMPED, TRANSFORM_STAMPED)
TF_TOPICS = ("/tf", "/tf_static")


def _library_errors() -> tuple:
    """The exceptions rosbags and its storage back ends raise for damaged files."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error

    errs = [AnyReaderError, Reader1Error, Reader2Error, sqlite3.Error, struct.error, OSError,
            EOFError, ValueError, KeyError, IndexError, AssertionError]
    with contextlib.suppress(ImportError):
        from rosbags.serde import SerdeError
        errs.append(SerdeError)
    return tuple(errs)


@contextlib.contextmanager
def bag_errors(path: Path, what: str = "cannot read the bag"):
    """Errors of the bag library inside the block -> InputError naming the bag (exit 2)."""
    try:
        yield
    except InputError:
        raise
    except _library_errors() as exc:
        text = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{what} (damaged or truncated?): {text}", path=str(path)) from None


@dataclass(frozen=True)
class Topic:
    name: str
    msgtype: str
    count: int
    connections: tuple = field(default=(), repr=False, compare=False)


class Bag:
    """An open bag (a context manager): `topics`, `messages(...)` deserialized, streaming."""

    def __init__(self, path):
        self.path = bag_path(path)
        self._reader = None

    def __enter__(self) -> "Bag":
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        with bag_errors(self.path, "cannot open the bag"):
            self._reader = AnyReader([self.path],
                                     default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self._reader.open()
        return self

    def __exit__(self, *exc):
        if self._reader is not None:
            with contextlib.suppress(Exception):
                self._reader.close()
            self._reader = None

    @property
    def topics(self) -> dict[str, Topic]:
        out = {}
        for c in self._reader.connections:
            prev = out.get(c.topic)
            conns = (prev.connections if prev else ()) + (c,)
            out[c.topic] = Topic(c.topic, c.msgtype, (prev.count if prev else 0) + int(c.msgcount),
                                 conns)
        return dict(sorted(out.items()))

    def topics_of(self, *msgtypes: str) -> list[str]:
        return [t.name for t in self.topics.values() if t.msgtype in msgtypes]

    def require(self, topic: str, msgtypes: tuple, role: str) -> Topic:
        """The topic, or InputError naming it: absent, or of a type handeye does not read as `role`."""
        t = self.topics.get(topic)
        if t is None:
            have = ", ".join(self.topics) or "none"
            raise InputError(f"no topic '{topic}' in the bag (topics: {have})", path=str(self.path),
                             field=role)
        if t.msgtype not in msgtypes:
            raise InputError(f"topic '{topic}' holds {t.msgtype}, a message type handeye does not "
                             f"read as {role} (expected {' or '.join(msgtypes)})",
                             path=str(self.path), field=role)
        return t

    def messages(self, topics, raw: bool = False):
        """(topic, msgtype, t_ns, message) of `topics` in receive-time order; `raw`: the serialized
        bytes instead of the message.  Streams: one message in memory at a time."""
        conns = [c for t in topics for c in self.topics[t].connections]
        if not conns:
            return
        it = self._reader.messages(connections=conns)
        while True:
            with bag_errors(self.path):
                try:
                    con, t_ns, data = next(it)
                except StopIteration:
                    return
                msg = data if raw else self._deserialize(con, data)
            yield con.topic, con.msgtype, int(t_ns), msg

    def _deserialize(self, con, data):
        try:
            return self._reader.deserialize(data, con.msgtype)
        except Exception as exc:  # the type store cannot decode this type (no definition, bad data)
            if isinstance(exc, _library_errors()) or type(exc).__module__.startswith("rosbags"):
                raise InputError(f"cannot decode a {con.msgtype} message on topic '{con.topic}' "
                                 f"({str(exc).strip()[:160] or type(exc).__name__})",
                                 path=str(self.path)) from None
            raise


# ------------------------------------------------------------------------------ what a bag holds

@dataclass(frozen=True)
class TopicSummary:
    name: str
    msgtype: str
    count: int
    rate_hz: float | None
    first_s: float | None
    last_s: float | None


@dataclass(frozen=True)
class BagSummary:
    path: Path
    ros: str                       # "ROS 1" | "ROS 2 (sqlite3)" | "ROS 2 (mcap)"
    duration_s: float
    topics: list
    tf: TfBuffer

    def text(self) -> str:
        """The topics table and the tf tree, as `handeye bag` prints them."""
        w = max([len(t.name) for t in self.topics] + [5])
        tw = max([len(t.msgtype) for t in self.topics] + [4])
        lines = [f"{self.path}  {self.ros}, {self.duration_s:.2f} s", "",
                 f"{'topic':<{w}}  {'type':<{tw}}  {'count':>7}  {'rate_hz':>8}"]
        for t in self.topics:
            rate = "-" if t.rate_hz is None else f"{t.rate_hz:.1f}"
            lines.append(f"{t.name:<{w}}  {t.msgtype:<{tw}}  {t.count:>7}  {rate:>8}")
        lines += ["", "tf tree (static edges marked [static], dynamic ones with their rate):"]
        lines += self.tf.tree_lines() or ["  (no /tf or /tf_static messages)"]
        return "\n".join(lines)


def _storage(path: Path) -> str:
    if path.is_file():
        return "ROS 1"
    kinds = {p.suffix for p in path.iterdir()}
    return "ROS 2 (mcap)" if ".mcap" in kinds else "ROS 2 (sqlite3)"


def summarize(path, progress=None) -> BagSummary:
    """Topics (type, count, rate over the receive times), duration and the tf tree of a bag; one
    pass over the bag, deserializing only /tf and /tf_static. `progress()` is called per message."""
    tf = TfBuffer()
    first, last = {}, {}
    with Bag(path) as bag:
        topics = bag.topics
        for name, mtype, t_ns, data in bag.messages(list(topics), raw=True):
            first.setdefault(name, t_ns)
            last[name] = t_ns
            if name in TF_TOPICS and mtype == TF:
                with bag_errors(bag.path):
                    tf.add(bag._deserialize(topics[name].connections[0], data), name == "/tf_static")
            if progress is not None:
                progress()
        tf.finish()
        rows = []
        for t in topics.values():
            f, l_ = first.get(t.name), last.get(t.name)
            span = None if f is None else (l_ - f) * 1e-9
            rate = (t.count - 1) / span if span and t.count > 1 else None
            rows.append(TopicSummary(t.name, t.msgtype, t.count, rate,
                                     None if f is None else f * 1e-9, None if l_ is None else l_ * 1e-9))
    t_all = [v for v in first.values()] + [v for v in last.values()]
    dur = (max(t_all) - min(t_all)) * 1e-9 if t_all else 0.0
    return BagSummary(bag.path, _storage(bag.path), dur, rows, tf)
