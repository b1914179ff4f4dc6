"""The sample record every stage after pairing works on: one camera observation and its robot pose.

Frames and units (docs/conventions.md): `T_cam_board` is the board's pose in the camera (as PnP
gives it), `T_base_tcp` the robot's TCP pose in its base frame, both float64 4x4 in metres;
`t_s` the camera time and `t_robot_s` the robot-clock time the robot pose was taken at
(`t_robot = t_cam + offset_s`), seconds; `rms_px` pixels.

A sample is used while its `reason` is None; a used sample has its board pose, and from pairing
on its robot pose too (pairing drops, as `unpaired`, every sample it cannot give one). Filters never delete: they return a keep mask and a
Reason per dropped item, and `Samples.drop` marks them, so every count of what was dropped and why
comes from the same records (`Samples.reason_counts`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Iterator, Sequence

import numpy as np

from pipeline.core.reasons import Reason, count_reasons


def _pose_or_none(T, what: str):
    if T is None:
        return None
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"Sample.{what}: expected a finite 4x4 pose or None, got shape {T.shape}")
    return T


def _float_or_none(v):
    return None if v is None else float(v)


@dataclass(frozen=True)
class Sample:
    """One camera sample: its name (image file or pose-file sample), poses, times, quality figures,
    and why it is not used (`reason`, None while it is)."""

    name: str
    T_cam_board: np.ndarray | None = None
    T_base_tcp: np.ndarray | None = None
    t_s: float | None = None
    t_robot_s: float | None = None
    robot_index: int | None = None
    rms_px: float | None = None
    ambiguous: bool = False
    sha256: str | None = None
    reason: Reason | None = None

    def __post_init__(self):
        object.__setattr__(self, "name", str(self.name))
        object.__setattr__(self, "T_cam_board", _pose_or_none(self.T_cam_board, "T_cam_board"))
        object.__setattr__(self, "T_base_tcp", _pose_or_none(self.T_base_tcp, "T_base_tcp"))
        for f in ("t_s", "t_robot_s", "rms_px"):
            object.__setattr__(self, f, _float_or_none(getattr(self, f)))
        if self.robot_index is not None:
            object.__setattr__(self, "robot_index", int(self.robot_index))
        object.__setattr__(self, "ambiguous", bool(self.ambiguous))
        if self.reason is not None and not isinstance(self.reason, Reason):
            raise ValueError(f"Sample {self.name}: reason must be a Reason, got {self.reason!r}")
        if self.reason is None and self.T_cam_board is None:
            raise ValueError(f"Sample {self.name}: a used sample needs a T_cam_board")

    @property
    def used(self) -> bool:
        return self.reason is None

    def drop(self, reason: Reason) -> "Sample":
        """This sample marked as not used (the first reason given stays)."""
        return self if self.reason is not None else replace(self, reason=reason)

    def as_dict(self) -> dict:
        pose = (lambda T: None if T is None else T.tolist())  # noqa: E731
        return {"name": self.name, "used": self.used,
                "reason": None if self.reason is None else self.reason.as_dict(),
                "t_s": self.t_s, "t_robot_s": self.t_robot_s, "robot_index": self.robot_index,
                "rms_px": self.rms_px, "ambiguous": self.ambiguous, "sha256": self.sha256,
                "T_base_tcp": pose(self.T_base_tcp), "T_cam_board": pose(self.T_cam_board)}

    @classmethod
    def from_dict(cls, d: dict) -> "Sample":
        return cls(name=d["name"], T_cam_board=d.get("T_cam_board"), T_base_tcp=d.get("T_base_tcp"),
                   t_s=d.get("t_s"), t_robot_s=d.get("t_robot_s"), robot_index=d.get("robot_index"),
                   rms_px=d.get("rms_px"), ambiguous=bool(d.get("ambiguous", False)),
                   sha256=d.get("sha256"), reason=Reason.from_dict(d.get("reason")))


@dataclass(frozen=True)
class Samples:
    """Every camera sample of a run, used and dropped, in camera order."""

    items: tuple

    def __post_init__(self):
        object.__setattr__(self, "items", tuple(self.items))
        if not all(isinstance(s, Sample) for s in self.items):
            raise ValueError("Samples: expected Sample items")

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self) -> Iterator[Sample]:
        return iter(self.items)

    @property
    def used_index(self) -> np.ndarray:
        """Indices (into `items`) of the used samples."""
        return np.asarray([k for k, s in enumerate(self.items) if s.used], dtype=int)

    @property
    def used(self) -> tuple:
        return tuple(s for s in self.items if s.used)

    @property
    def dropped(self) -> tuple:
        return tuple(s for s in self.items if not s.used)

    @property
    def names(self) -> list[str]:
        """Names of the used samples."""
        return [s.name for s in self.items if s.used]

    @property
    def T_base_tcp(self) -> np.ndarray:
        """(m, 4, 4) robot poses of the used samples (after pairing: every one has its pose)."""
        used = self.used
        if any(s.T_base_tcp is None for s in used):
            raise ValueError("Samples.T_base_tcp: a used sample has no robot pose (not paired yet)")
        return _stack([s.T_base_tcp for s in used])

    @property
    def T_cam_board(self) -> np.ndarray:
        """(m, 4, 4) board poses of the used samples."""
        return _stack([s.T_cam_board for s in self.used])

    def reason_counts(self) -> dict:
        return count_reasons(s.reason for s in self.items)

    def drop(self, keep: Sequence[bool], reasons: Sequence) -> "Samples":
        """Apply a filter's result over the *used* samples: `keep` (m,) and a Reason per dropped one."""
        idx = self.used_index
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (len(idx),) or len(reasons) != len(idx):
            raise ValueError(f"Samples.drop: expected {len(idx)} keep flags and reasons, got "
                             f"{keep.shape} and {len(reasons)}")
        items = list(self.items)
        for k, i in enumerate(idx):
            if not keep[k]:
                if not isinstance(reasons[k], Reason):
                    raise ValueError(f"Samples.drop: sample {items[i].name} needs a Reason")
                items[i] = items[i].drop(reasons[k])
        return Samples(items)

    def as_doc(self) -> dict:
        return {"frames": "T_base_tcp: TCP into robot base; T_cam_board: board into camera; metres; "
                          "t_s camera clock, t_robot_s robot clock, seconds",
                "samples": [s.as_dict() for s in self.items],
                "reasons": self.reason_counts()}

    @classmethod
    def from_doc(cls, doc: dict) -> "Samples":
        return cls(tuple(Sample.from_dict(d) for d in doc["samples"]))


def _stack(poses) -> np.ndarray:
    return np.asarray(poses, dtype=float).reshape(-1, 4, 4)
