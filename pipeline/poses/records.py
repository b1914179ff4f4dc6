"""The records of read poses: `PoseForm` (how a file was read) and the series `RobotPoses`
(`T_base_tcp`) and `CameraPoses` (`T_cam_board`).

Frames and units (docs/conventions.md): a robot series holds `T_base_tcp` (maps TCP coordinates
into the base frame), a camera series `T_cam_board` (the board's pose in the camera, as PnP gives
it); float64 (n, 4, 4), metres, radians; times `t_s` seconds on the file's own clock.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import ClassVar

import numpy as np

from pipeline.core.errors import InputError
from pipeline.poses.raw import all_finite

KINDS = ("robot", "camera")
CANONICAL = {"robot": "T_base_tcp", "camera": "T_cam_board"}
INVERSE_NAME = {"robot": "T_tcp_base", "camera": "T_board_cam"}
UNITS = {"m": 1.0, "mm": 1e-3}

# What only a file reader measures: a form a format fixes (PoseForm.fixed) leaves these out.
_MEASURED = ("count", "units_guess", "median_translation_file_units", "rotation_fields",
             "time_field", "times", "repeated_timestamps", "max_rotation_drift")
# What some file forms add at the end: CSV columns, a capture's time columns, a folder's files.
_EXTRA = ("columns", "time_columns_available", "files", "stamp_model")


@dataclass(frozen=True)
class PoseForm:
    """What was read and what was assumed: the format, the direction the file holds (`holds`,
    `inverted` and its source), the units and the rotation form with their sources ("option",
    "format", "columns", "assumed", "guess (...)") and the candidates the file leaves open for
    the convention check (pipeline.poses.conventions), the time column, notes; `stamp_model` where
    jittered stamps that stepped back were replaced by their fixed-rate model (pipeline.poses.stamps).

    `as_dict()` is the record the result file and the stage products carry, keys in field order.
    """

    format: str
    kind: str
    holds: str
    count: int | None = None
    units: str = "m"
    units_source: str = "format"
    units_guess: str | None = None
    units_guess_strength: str = "clear"
    median_translation_file_units: float | None = None
    units_candidates: tuple = ("m",)
    rotation: str = "matrix"
    rotation_source: str = "format"
    rotation_fields: tuple | None = None
    rotation_candidates: tuple = ("matrix",)
    rotation_alternatives: tuple = ()
    inverted: bool = False
    inverted_source: str = "format"
    time_field: str | None = None
    times: bool | None = None
    repeated_timestamps: int | None = None
    names: bool = False
    max_rotation_drift: float | None = None
    notes: tuple = ()
    columns: tuple | None = None
    time_columns_available: tuple | None = None
    files: tuple | None = None
    stamp_model: dict | None = None

    @classmethod
    def fixed(cls, format: str, kind: str, *, names: bool = False, notes=()) -> "PoseForm":
        """The form of poses whose format fixes everything (PnP board poses, a bag's tf chain or
        pose topic): T_base_tcp / T_cam_board rotation matrices in metres."""
        return cls(format, kind, CANONICAL[kind], names=names, notes=tuple(notes))

    def as_dict(self) -> dict:
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if (f.name in _MEASURED and self.count is None) or (f.name in _EXTRA and v is None):
                continue
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out


@dataclass(frozen=True, kw_only=True)
class PoseSeries:
    """Poses of one kind in their canonical direction, named by frame in the subclasses
    (`RobotPoses.T_base_tcp`, `CameraPoses.T_cam_board`), with what they share: `t_s` (n,)
    seconds or None; `names` (image/file stems) or None; `source` the path read; `form`."""

    t_s: np.ndarray | None = None
    names: list[str] | None = None
    source: str = ""
    form: PoseForm
    kind: ClassVar[str]

    @property
    def name(self) -> str:
        """The frame name of the poses: "T_base_tcp" or "T_cam_board"."""
        return CANONICAL[self.kind]

    def __post_init__(self):
        T = np.asarray(getattr(self, self.name), dtype=float)
        if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] < 1:
            raise InputError(f"expected (n, 4, 4) poses, got shape {T.shape}", path=self.source)
        if not all_finite(T):
            raise InputError("expected finite poses", path=self.source)
        object.__setattr__(self, self.name, T)
        if self.t_s is not None:
            t = np.asarray(self.t_s, dtype=float)
            if t.shape != (T.shape[0],):
                raise InputError(f"expected {T.shape[0]} times, got shape {t.shape}", path=self.source)
            object.__setattr__(self, "t_s", t)
        if self.names is not None:
            if len(self.names) != T.shape[0]:
                raise InputError(f"expected {T.shape[0]} names, got {len(self.names)}",
                                 path=self.source)
            object.__setattr__(self, "names", [str(n) for n in self.names])

    def __len__(self) -> int:
        return int(getattr(self, self.name).shape[0])

    def subset(self, index) -> "PoseSeries":
        idx = np.asarray(index)
        names = None if self.names is None else [self.names[i] for i in np.arange(len(self))[idx]]
        return replace(self, **{self.name: getattr(self, self.name)[idx]}, names=names,
                       t_s=None if self.t_s is None else self.t_s[idx])


@dataclass(frozen=True, kw_only=True)
class RobotPoses(PoseSeries):
    """Robot poses `T_base_tcp` (n, 4, 4), metres."""

    T_base_tcp: np.ndarray
    kind: ClassVar[str] = "robot"


@dataclass(frozen=True, kw_only=True)
class CameraPoses(PoseSeries):
    """Board poses in the camera `T_cam_board` (n, 4, 4), metres."""

    T_cam_board: np.ndarray
    kind: ClassVar[str] = "camera"


def pose_series(kind: str, poses, **shared) -> PoseSeries:
    """The series of `kind` ("robot" or "camera") holding `poses` in its canonical frame."""
    if kind == "robot":
        return RobotPoses(T_base_tcp=poses, **shared)
    if kind == "camera":
        return CameraPoses(T_cam_board=poses, **shared)
    raise InputError(f"expected kind robot or camera, got '{kind}'", path=shared.get("source"))
