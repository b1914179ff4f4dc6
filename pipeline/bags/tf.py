"""The tf buffer: `/tf` and `/tf_static` as a tree of frames, chained between any two of them.

Frames and units (docs/conventions.md): an edge `parent -> child` holds `T_parent_child` (a
TransformStamped's `header.frame_id` is the parent, `child_frame_id` the child); metres; stamps in
seconds.  `lookup(a, b, t)` is `T_a_b` at the times `t`: the product of the edges on the path from
`a` up to the frames' common ancestor and down to `b` (an edge walked upwards inverted), each
dynamic edge interpolated at `t` with pipeline.associate.interpolate (slerp and linear, never
extrapolated, refused across holes in its log), static edges constant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.associate.interpolate import interpolate_poses
from pipeline.core import se3
from pipeline.core.errors import InputError


def transform_row(tr) -> list:
    """geometry_msgs/Transform -> [x, y, z, qx, qy, qz, qw]."""
    t, q = tr.translation, tr.rotation
    return [t.x, t.y, t.z, q.x, q.y, q.z, q.w]


def pose_row(pose) -> list:
    """geometry_msgs/Pose -> [x, y, z, qx, qy, qz, qw]."""
    p, q = pose.position, pose.orientation
    return [p.x, p.y, p.z, q.x, q.y, q.z, q.w]


def stamp_ns(msg) -> int:
    """The header stamp of a message (ROS 1 and ROS 2 stamps alike), ns."""
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(getattr(s, "nanosec", getattr(s, "nsec", 0)))


def rows_to_T(rows, what: str) -> np.ndarray:
    """(n, 7) [x, y, z, qx, qy, qz, qw] -> (n, 4, 4); InputError naming `what` for a quaternion
    that is not a unit one (ROS drivers send normalised quaternions; a zero one is a bug)."""
    r = np.asarray(rows, float).reshape(-1, 7)
    if not np.all(np.isfinite(r)):
        raise InputError(f"{what}: expected finite transforms", field="tf")
    q = r[:, 3:]
    norm = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norm - 1.0) > 1e-3):
        raise InputError(f"{what}: expected unit quaternions, got norm {float(norm[np.argmax(np.abs(norm - 1))]):.6g}",
                         field="tf")
    return se3.T_from_quat_xyzw(r[:, :3], q / norm[:, None])


def _strip(frame: str) -> str:
    return str(frame).lstrip("/")        # tf2 drops a leading slash (ROS 1 habits)


@dataclass
class _Edge:
    parent: str
    child: str
    static: bool
    t: list
    T: list

    def arrays(self):
        t = np.asarray(self.t, float)
        order = np.argsort(t, kind="stable")
        t = t[order]
        T = rows_to_T(np.asarray(self.T, float)[order], f"tf {self.parent} -> {self.child}")
        keep = np.r_[True, np.diff(t) > 0]          # one transform per stamp: the first kept
        self.t, self.T = t[keep], T[keep]


class TfBuffer:
    """Every transform of /tf and /tf_static (`add` per TFMessage, then `finish`)."""

    def __init__(self):
        self.edges: dict[str, _Edge] = {}          # child -> its edge (a tree: one parent each)

    def add(self, msg, static: bool):
        for ts in msg.transforms:
            parent, child = _strip(ts.header.frame_id), _strip(ts.child_frame_id)
            e = self.edges.get(child)
            if e is None:
                e = self.edges[child] = _Edge(parent, child, static, [], [])
            elif e.parent != parent:
                raise InputError(f"tf frame '{child}' has two parents, '{e.parent}' and '{parent}' "
                                 "(tf must be a tree)", field="tf")
            e.static = e.static and static
            e.t.append(stamp_ns(ts) * 1e-9)
            e.T.append(transform_row(ts.transform))

    def finish(self) -> "TfBuffer":
        for e in self.edges.values():
            if isinstance(e.t, list):
                e.arrays()
            if e.static or len(e.t) == 1:
                e.static = True
                e.t, e.T = e.t[-1:], e.T[-1:]       # a latched transform: the last one holds
        return self

    # -------------------------------------------------------------------------------- the tree

    @property
    def frames(self) -> list[str]:
        out = set(self.edges)
        out.update(e.parent for e in self.edges.values())
        return sorted(out)

    def children(self, frame: str) -> list[str]:
        return sorted(c for c, e in self.edges.items() if e.parent == frame)

    def roots(self) -> list[str]:
        return sorted(f for f in self.frames if f not in self.edges)

    def ancestors(self, frame: str) -> list[str]:
        """`frame`, its parent, ..., the root."""
        out = [frame]
        while out[-1] in self.edges and len(out) <= len(self.edges):
            out.append(self.edges[out[-1]].parent)
        return out

    def path(self, a: str, b: str) -> tuple[list, list]:
        """(edges walked up from a, edges walked down to b), or InputError naming the frames."""
        a, b = _strip(a), _strip(b)
        for f in (a, b):
            if f not in self.frames:
                raise InputError(f"tf frame '{f}' is not in the bag's tf tree (frames: "
                                 f"{', '.join(self.frames) or 'none'})", field="robot_frames")
        up_a, up_b = self.ancestors(a), self.ancestors(b)
        common = next((f for f in up_a if f in up_b), None)
        if common is None:
            raise InputError(f"tf frame '{b}' is never connected to '{a}' (their roots are "
                             f"'{up_b[-1]}' and '{up_a[-1]}')", field="robot_frames")
        up = [self.edges[f] for f in up_a[:up_a.index(common)]]
        down = [self.edges[f] for f in reversed(up_b[:up_b.index(common)])]
        return up, down

    def dynamic_edges(self, a: str, b: str) -> list:
        up, down = self.path(a, b)
        return [e for e in up + down if not e.static]

    # ----------------------------------------------------------------------------- lookups

    def lookup(self, a: str, b: str, t_s, max_gap_s: float | None = None):
        """(T_a_b (m, 4, 4), keep (m,), reasons {index: why}) at the times `t_s` (seconds)."""
        t = np.atleast_1d(np.asarray(t_s, float))
        up, down = self.path(a, b)
        T = np.broadcast_to(np.eye(4), (len(t), 4, 4)).copy()
        keep = np.ones(len(t), bool)
        reasons = {}

        def edge_at(e):
            if e.static:
                return np.broadcast_to(e.T[0], (len(t), 4, 4))
            if len(e.t) < 2:
                raise InputError(f"tf edge {e.parent} -> {e.child} has fewer than 2 transforms",
                                 field="tf")
            r = interpolate_poses(e.T, e.t, t, max_gap_s=max_gap_s)
            for i, why in r.reasons.items():
                reasons.setdefault(i, f"tf {e.parent} -> {e.child}: {why}")
            keep[~r.keep] = False
            return r.T

        return self._chain(up, down, edge_at, T), keep, reasons

    @staticmethod
    def _chain(up, down, edge_at, T):
        # Walking up from a: T_a_parent = inv(T_parent_a); down to b: T_parent_child as it is.
        for e in up:
            T = T @ se3.inv(edge_at(e))
        for e in down:
            T = T @ edge_at(e)
        return T

    def stamps(self, a: str, b: str) -> np.ndarray:
        """The stamps where some dynamic edge of the chain a -> b has a transform, inside the
        span every dynamic edge covers (the chain's own timeline; static chains: none)."""
        dyn = self.dynamic_edges(a, b)
        if not dyn:
            return np.zeros(0)
        lo = max(e.t[0] for e in dyn)
        hi = min(e.t[-1] for e in dyn)
        t = np.unique(np.concatenate([e.t for e in dyn]))
        return t[(t >= lo) & (t <= hi)]

    # ------------------------------------------------------------------------------- printing

    def rate_hz(self, e) -> float | None:
        if e.static or len(e.t) < 2 or e.t[-1] <= e.t[0]:
            return None
        return (len(e.t) - 1) / (e.t[-1] - e.t[0])

    def tree_lines(self) -> list[str]:
        lines = []

        def walk(frame, depth):
            for c in self.children(frame):
                e = self.edges[c]
                tag = "[static]" if e.static else f"[{len(e.t)} transforms, {self.rate_hz(e) or 0:.1f} Hz]"
                lines.append(f"{'  ' * depth}{c}  {tag}")
                walk(c, depth + 1)

        for r in self.roots():
            lines.append(f"  {r}")
            walk(r, 2)
        return lines

    def robot_candidates(self) -> list[tuple[str, str]]:
        """The (base, tool) pairs a robot driver's tree suggests: base the parent of a topmost
        dynamic edge (everything above it static), tool a leaf below that edge reached through
        at least one dynamic edge."""
        out = []
        for child, e in sorted(self.edges.items()):
            if e.static or any(not self.edges[f].static for f in self.ancestors(e.parent)[:-1]):
                continue
            for leaf in self._leaves(child):
                out.append((e.parent, leaf))
        return out

    def _leaves(self, frame: str) -> list[str]:
        kids = self.children(frame)
        if not kids:
            return [frame]
        return [leaf for k in kids for leaf in self._leaves(k)]
