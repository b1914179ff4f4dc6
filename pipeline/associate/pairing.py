"""Pair camera observations with robot poses: by index, by image name, or by time (or `none`: two
sets of the same stations in unknown order, carried side by side but not paired).

Frames and units: robot poses `T_base_tcp`, camera poses `T_cam_board` (float64 4x4, metres); times
in seconds.  Clocks relate by `t_robot = t_cam + offset_s` (time-alignment.md); by-time pairing
interpolates the robot stream at `t_cam + offset_s` (slerp on rotation, linear on translation),
never extrapolates past the log, and refuses samples whose bracketing robot samples are more than
`max_gap_s` apart.  Estimating the offset belongs to pipeline.associate.timesync; this module takes it.

Pure core (`interpolate_poses`, `pair_*`, `image_times_from_names`) + a thin shell
(`read_image_times` for the `image,host_time` sidecar CSV).  Filters return a keep mask over the
camera samples and a reason per dropped sample.
"""

from __future__ import annotations

import csv
import datetime as dt
import math
import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from pipeline.associate.interpolate import Interpolated
from pipeline.associate.interpolate import interpolate_poses as _interpolate
from pipeline.core.errors import InputError, SyncError
from pipeline.poses.records import CameraPoses, PoseSeries, RobotPoses

PAIR_BY = ("index", "name", "time", "none")


def interpolate_poses(series: PoseSeries | tuple, t_query, max_gap_s: float | None = None
                      ) -> Interpolated:
    """Poses of a timed series at `t_query` (same clock as `series.t_s`): `series` is a
    `RobotPoses` or `CameraPoses` with times, or a tuple `(T (n,4,4), t_s (n,))`; see
    pipeline.associate.interpolate for the rules."""
    T, t_s = (getattr(series, series.name), series.t_s) if isinstance(series, PoseSeries) else series
    if t_s is None:
        raise SyncError("cannot interpolate a pose series without times")
    return _interpolate(T, t_s, t_query, max_gap_s)


@dataclass(frozen=True)
class Pairing:
    """Camera samples matched to robot poses.

    `camera_index` (m,) the camera samples used, `robot_index` (m,) the robot sample of each (index
    and name pairing; None for time pairing, where `t_query_s` (m,) holds the robot-clock times
    interpolated at); `T_base_tcp`, `T_cam_board` (m, 4, 4) the pairs; `names` of the pairs;
    `keep` (n_camera,) mask; `reasons` {camera name or index: why dropped}; `source` where the
    pairing came from (e.g. "name: image column", "time: images.csv host_time").
    """

    by: str
    camera_index: np.ndarray
    robot_index: np.ndarray | None
    t_query_s: np.ndarray | None
    T_base_tcp: np.ndarray
    T_cam_board: np.ndarray
    names: list[str] | None
    keep: np.ndarray
    reasons: dict
    source: str
    offset_s: float | None = None
    max_gap_s: float | None = None
    notes: list = field(default_factory=list)

    def __post_init__(self):
        if len(self.T_base_tcp) != len(self.T_cam_board) or len(self.camera_index) != len(
                self.T_cam_board):
            raise ValueError("Pairing: robot, camera and index arrays must have one row per pair")
        if self.by not in PAIR_BY:
            raise ValueError(f"Pairing.by must be one of {PAIR_BY}")

    def __len__(self) -> int:
        return int(len(self.camera_index))

    def robot_poses(self, T_robot: np.ndarray, t_s=None) -> np.ndarray:
        """The paired robot poses taken from another reading (another interpretation) of the same
        robot samples: by index/name the same rows, by time re-interpolated at the same times."""
        if self.robot_index is not None:
            return np.asarray(T_robot, dtype=float)[self.robot_index]
        return interpolate_poses((T_robot, t_s), self.t_query_s, self.max_gap_s).T

    def subset(self, keep_pairs) -> "Pairing":
        """The pairs where `keep_pairs` (len(self),) is True; camera samples whose pair is left
        out are no longer marked kept (their reason belongs to whoever left them out)."""
        m = np.asarray(keep_pairs, dtype=bool)
        keep = np.zeros_like(self.keep)
        keep[self.camera_index[m]] = True
        return Pairing(self.by, self.camera_index[m],
                       None if self.robot_index is None else self.robot_index[m],
                       None if self.t_query_s is None else self.t_query_s[m], self.T_base_tcp[m],
                       self.T_cam_board[m],
                       None if self.names is None else [n for n, k in zip(self.names, m) if k],
                       keep, dict(self.reasons), self.source, self.offset_s, self.max_gap_s,
                       list(self.notes))

    def summary(self) -> dict:
        return {"by": self.by, "source": self.source, "pairs": len(self),
                "dropped": {str(k): v for k, v in self.reasons.items()},
                "offset_s": self.offset_s, "max_gap_s": self.max_gap_s, "notes": list(self.notes)}


def default_pair_by(robot: RobotPoses, camera: CameraPoses, camera_times=None) -> tuple[str, str]:
    """product.md's rule: by name where the robot file names images, else by time where both sides
    carry times, else by index.  Returns (rule, why)."""
    if robot.names is not None and camera.names is not None:
        return "name", "both files name their samples"
    has_cam_t = camera_times is not None or camera.t_s is not None
    if robot.t_s is not None and has_cam_t:
        return "time", "both sides carry times"
    return "index", "no names or times on both sides"


def pair_by_index(robot: RobotPoses, camera: CameraPoses) -> Pairing:
    if len(robot) != len(camera):
        raise InputError(f"pairing by index needs as many robot as camera poses, got {len(robot)} "
                         f"robot and {len(camera)} camera poses (use --pair-by name or time)",
                         path=robot.source, field="pair-by")
    idx = np.arange(len(camera))
    return Pairing("index", idx, idx.copy(), None, robot.T_base_tcp.copy(), camera.T_cam_board.copy(), camera.names,
                   np.ones(len(camera), bool), {}, "index: sample order of both files")


def pair_unordered(robot: RobotPoses, camera: CameraPoses) -> Pairing:
    """`pair_by: none`: the two files hold the same stations in an unknown order.  The rows are
    kept side by side only to carry the two sets; they are not pairs (robot_index is None), and
    only the correspondence-free solvers may read them (pipeline.solve.motions.solve_unpaired)."""
    if len(robot) != len(camera):
        raise InputError(f"pair-by none needs the same stations in both files, got {len(robot)} "
                         f"robot and {len(camera)} camera poses", path=robot.source,
                         field="pair-by")
    idx = np.arange(len(camera))
    return Pairing("none", idx, None, None, robot.T_base_tcp.copy(), camera.T_cam_board.copy(), camera.names,
                   np.ones(len(camera), bool), {},
                   "none: the same stations in unknown order (rows are not pairs)")


def name_key(name: str) -> str:
    """The case-folded stem of a sample name (either slash separates folders)."""
    return PurePosixPath(str(name).replace("\\", "/")).stem.strip().lower()


_TRAILING_NUMBER = re.compile(r"(\d+)(?!.*\d)")


def _number_key(name: str):
    m = _TRAILING_NUMBER.search(name_key(name))
    return int(m.group(1)) if m else None


def _unique(keys, series, what):
    seen = {}
    for i, k in enumerate(keys):
        if k in seen:
            raise InputError(f"pairing by name needs unique {what}, '{series.names[i]}' appears at "
                             f"samples {seen[k]} and {i}", path=series.source, field="image")
        seen[k] = i
    return seen


def pair_by_name(robot: RobotPoses, camera: CameraPoses) -> Pairing:
    """Match by file stem (case-insensitive); where no stem matches at all (pose_003 vs
    boardpose_003) fall back to the trailing number of the stems."""
    if robot.names is None or camera.names is None:
        side = robot if robot.names is None else camera
        raise InputError("pairing by name needs sample names (an 'image' column or one file per "
                         "pose) on both sides", path=side.source, field="image")
    rk = [name_key(n) for n in robot.names]
    ck = [name_key(n) for n in camera.names]
    how = "name: file stems"
    if not set(rk) & set(ck):
        rk2 = [_number_key(n) for n in robot.names]
        ck2 = [_number_key(n) for n in camera.names]
        if None not in rk2 and None not in ck2 and set(rk2) & set(ck2):
            rk, ck, how = rk2, ck2, "name: trailing number of the file stems"
    rmap = _unique(rk, robot, "robot names")
    _unique(ck, camera, "camera names")
    keep = np.zeros(len(camera), bool)
    ridx, reasons = [], {}
    for i, k in enumerate(ck):
        if k in rmap:
            keep[i] = True
            ridx.append(rmap[k])
        else:
            reasons[camera.names[i]] = "no robot pose with this name"
    cidx = np.flatnonzero(keep)
    ridx = np.asarray(ridx, dtype=int)
    notes = []
    unused = len(robot) - len(set(ridx.tolist()))
    if unused:
        notes.append(f"{unused} robot poses have no camera sample of the same name")
    return Pairing("name", cidx, ridx, None, robot.T_base_tcp[ridx], camera.T_cam_board[cidx],
                   [camera.names[i] for i in cidx], keep, reasons, how, notes=notes)


def pair_by_time(robot: RobotPoses, camera: CameraPoses, camera_t_s=None, offset_s: float = 0.0,
                 max_gap_s: float | None = None, source: str | None = None) -> Pairing:
    """Robot stream interpolated at `t_cam + offset_s` for every camera sample."""
    if robot.t_s is None:
        raise InputError("pairing by time needs robot times (a timestamp column)", path=robot.source,
                         field="timestamp")
    if camera_t_s is None:
        camera_t_s = camera.t_s
        source = source or f"time: camera file '{camera.form.time_field}'"
    if camera_t_s is None:
        raise InputError("pairing by time needs camera/image times (a timestamp column, a sidecar "
                         "image,host_time CSV, or a file-name pattern)", path=camera.source,
                         field="timestamp")
    tc = np.asarray(camera_t_s, dtype=float)
    if tc.shape != (len(camera),):
        raise InputError(f"expected {len(camera)} camera times, got {tc.shape}", path=camera.source)
    tq = tc + float(offset_s)
    it = interpolate_poses(robot, tq, max_gap_s)
    keep = it.keep.copy()
    reasons = {(camera.names[i] if camera.names else i): r for i, r in it.reasons.items()}
    cidx = np.flatnonzero(keep)
    gap = it.max_gap_s
    return Pairing("time", cidx, None, tq[cidx], it.T[cidx], camera.T_cam_board[cidx],
                   None if camera.names is None else [camera.names[i] for i in cidx], keep, reasons,
                   source or "time", float(offset_s), gap)


def pair(robot: RobotPoses, camera: CameraPoses, pair_by: str | None = None, camera_t_s=None,
         times_source: str | None = None, offset_s: float = 0.0,
         max_gap_s: float | None = None) -> Pairing:
    """Pair by the named rule, or by product.md's default rule when `pair_by` is None."""
    why = "stated"
    if pair_by is None:
        pair_by, why = default_pair_by(robot, camera, camera_t_s)
    if pair_by not in PAIR_BY:
        raise InputError(f"expected --pair-by index, name, time or none, got '{pair_by}'",
                         field="pair-by")
    if pair_by == "index":
        p = pair_by_index(robot, camera)
    elif pair_by == "none":
        p = pair_unordered(robot, camera)
    elif pair_by == "name":
        p = pair_by_name(robot, camera)
    else:
        p = pair_by_time(robot, camera, camera_t_s, offset_s, max_gap_s, times_source)
    p.notes.append(f"pair-by {pair_by} ({why})")
    return p


# ------------------------------------------------------------------------------ image times

_UNIT_S = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


def image_times_from_names(names, pattern: str | None = None, unit: str | None = None
                           ) -> tuple[np.ndarray, str]:
    """Times from file names.  `pattern` is a regex with a group `t` (or the first group); default:
    the last number in the stem.  `unit` s|ms|us|ns; by default a number with a decimal point is
    seconds and an integer is read by its digit count (epoch ns >= 18 digits, us >= 15, ms >= 12)."""
    rx = re.compile(pattern) if pattern else re.compile(r"(?P<t>\d+(?:\.\d+)?)(?!.*\d)")
    out = []
    for nm in names:
        stem = Path(str(nm)).stem if not pattern else str(nm)
        m = rx.search(stem)
        if not m:
            raise InputError(f"expected a time in the file name (pattern {rx.pattern!r})",
                             field=str(nm))
        txt = m.groupdict().get("t") or m.group(1 if m.groups() else 0)
        try:
            v = float(txt)
        except ValueError:
            raise InputError(f"expected a number for the time, got '{txt}'", field=str(nm)) from None
        u = unit
        if u is None:
            digits = len(txt.split(".")[0])
            u = "s" if "." in txt else ("ns" if digits >= 18 else "us" if digits >= 15 else
                                        "ms" if digits >= 12 else "s")
        if u not in _UNIT_S:
            raise InputError(f"expected a time unit s, ms, us or ns, got '{u}'", field="unit")
        out.append(v * _UNIT_S[u])
    return np.asarray(out, float), f"file-name pattern {rx.pattern!r}"


def read_image_times(path, names=None, time_column: str = "host_time") -> tuple[np.ndarray, str]:
    """Sidecar CSV `image,host_time`: times for `names` (all rows, in order, when names is None)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the image-times CSV ({exc})", path=str(p)) from None
    try:
        rows = list(csv.reader(text.splitlines()))
    except csv.Error as exc:
        raise InputError(f"expected CSV image,{time_column} ({exc})", path=str(p)) from None
    rows = [(i + 1, r) for i, r in enumerate(rows) if r and any(c.strip() for c in r)]
    if not rows:
        raise InputError("expected a header image,host_time", path=str(p), line=1)
    header = [c.strip().lower() for c in rows[0][1]]
    if "image" not in header or time_column.lower() not in header:
        raise InputError(f"expected columns image and {time_column}, got {header}", path=str(p),
                         line=rows[0][0])
    ki, kt = header.index("image"), header.index(time_column.lower())
    table = {}
    order = []
    for no, r in rows[1:]:
        if len(r) <= max(ki, kt):
            raise InputError(f"expected {len(header)} values", path=str(p), line=no)
        try:
            t = float(r[kt])
        except ValueError:
            raise InputError(f"expected a number, got '{r[kt][:30]}'", path=str(p), line=no,
                             field=time_column) from None
        if not math.isfinite(t):
            raise InputError("expected a finite time", path=str(p), line=no, field=time_column)
        key = name_key(r[ki])
        table[key] = t
        order.append(t)
    src = f"sidecar {p.name} column {time_column}"
    if names is None:
        return np.asarray(order, float), src
    out = []
    for nm in names:
        k = name_key(nm)
        if k not in table:
            raise InputError(f"expected a time for image '{nm}'", path=str(p), field="image")
        out.append(table[k])
    return np.asarray(out, float), src


_EXIF_IFD = 0x8769
_TAGS = {"DateTimeOriginal": 36867, "SubSecTimeOriginal": 37521, "OffsetTimeOriginal": 36881,
         "DateTime": 306, "SubSecTime": 37520, "OffsetTime": 36880}


def image_times_from_exif(paths) -> tuple[np.ndarray, str]:
    """Times (s since the Unix epoch) from EXIF DateTimeOriginal (+ SubSecTimeOriginal, +
    OffsetTimeOriginal), falling back to DateTime.  Without an offset tag the clock is taken as UTC
    (said in the source string): only differences matter once the offset to the robot is known.
    EXIF stores whole seconds plus an optional sub-second string, so this is the coarsest source."""
    from PIL import Image, UnidentifiedImageError

    out, naive = [], False
    for path in paths:
        try:
            with Image.open(path) as im:
                exif = im.getexif()
                sub = exif.get_ifd(_EXIF_IFD)
        except (OSError, UnidentifiedImageError, ValueError) as exc:
            raise InputError(f"cannot read EXIF ({exc})", path=str(path)) from None
        stamp = sub.get(_TAGS["DateTimeOriginal"]) or exif.get(_TAGS["DateTime"])
        if not stamp:
            raise InputError("expected an EXIF DateTimeOriginal or DateTime tag", path=str(path))
        frac = str(sub.get(_TAGS["SubSecTimeOriginal"]) or sub.get(_TAGS["SubSecTime"]) or "")
        off = str(sub.get(_TAGS["OffsetTimeOriginal"]) or sub.get(_TAGS["OffsetTime"]) or "")
        try:
            t = dt.datetime.strptime(str(stamp).strip("\x00 "), "%Y:%m:%d %H:%M:%S")
            if off:
                sign = -1 if off.startswith("-") else 1
                hh, mm = off.lstrip("+-").split(":")
                t = t.replace(tzinfo=dt.timezone(sign * dt.timedelta(hours=int(hh),
                                                                      minutes=int(mm))))
            else:
                naive = True
                t = t.replace(tzinfo=dt.timezone.utc)
            digits = "".join(ch for ch in frac if ch.isdigit())
            value = t.timestamp() + (float("0." + digits) if digits else 0.0)
        except ValueError:
            raise InputError(f"expected an EXIF time 'YYYY:MM:DD HH:MM:SS', got '{stamp}'",
                             path=str(path)) from None
        out.append(value)
    src = "EXIF DateTimeOriginal" + (" (no offset tag: taken as UTC)" if naive else "")
    return np.asarray(out, float), src
