"""From what a parser found to the typed series: the guessing and the choices a file leaves open.

Units (metres or millimetres) are guessed from the translation magnitudes unless an option or the
format states them; the rotation form is the option's, the format's, the one the column names
suggest, or an assumed default; the direction is the option's, the format's, or T_base_tcp /
T_cam_board.  `build_series` records each choice and its source in the `PoseForm`, with the
candidates the file leaves open (`units_candidates`, `rotation_candidates`), so that the
convention check (pipeline.poses.conventions) can try the alternatives.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from pipeline.core import se3
from pipeline.poses.raw import RawPoses, fail, finite_array
from pipeline.poses.records import CANONICAL, INVERSE_NAME, UNITS, PoseForm, PoseSeries, pose_series
from pipeline.poses.stamps import fit_stamps

# Median translation norm (file units) above which a file is taken to be in millimetres: a robot's
# reach and a board's distance are 0.05-5 m, i.e. 50-5000 mm.  Between the two limits the guess is
# weak and says so.
_MM_ABOVE = 20.0
_M_BELOW = 5.0
# Rotation drift (Frobenius |R^T R - I|) repaired silently below the first figure (files with six
# decimals sit near 1e-6), repaired with a warning below the second, rejected above it.
_DRIFT_SILENT = 1e-4
_DRIFT_REPAIR = 5e-2
_QUAT_SILENT = 1e-4
_QUAT_REPAIR = 1e-2
# Magnitudes no pose file means (file units): a translation beyond a kilometre in millimetres, or a
# rotation angle beyond 1e4 (degrees or radians) is a corrupt field, and float precision would turn
# it into an arbitrary pose without an error.
_POS_LIMIT = 1e6
_ANGLE_LIMIT = 1e4
_ROTATION_RE = re.compile(r"^(rotvec|matrix|quat-xyzw|quat-wxyz|euler-([xyzXYZ]{3})-(deg|rad))$")


def parse_rotation_option(rotation: str | None, path) -> tuple[str, str | None, str | None]:
    if rotation is None:
        return None, None, None
    m = _ROTATION_RE.match(str(rotation).strip())
    if not m:
        fail(f"expected --rotation rotvec, quat-xyzw, quat-wxyz, euler-<order>-deg|rad (e.g. "
             f"euler-xyz-deg, euler-ZYX-rad) or matrix, got '{rotation}'", path, None, "rotation")
    order = m.group(2)
    if order and order.islower() == order.isupper():
        fail(f"expected an Euler order all lower (extrinsic) or all upper (intrinsic) case, got "
             f"'{order}'", path, None, "rotation")
    return m.group(1), order, m.group(3)


def rotation_candidates(raw_kind: str, values: np.ndarray) -> list[str]:
    """Rotation forms a file with this rotation field could plausibly hold, most likely first."""
    if raw_kind == "matrix":
        return ["matrix"]
    if raw_kind == "quat":
        return ["quat-xyzw", "quat-wxyz"]
    mx = largest_magnitude(values)
    norm = math.sqrt(float(np.einsum("...i,...i->...", values, values).max(initial=0.0)))
    out = []
    if norm <= 2 * math.pi + 1e-6:
        out.append("rotvec")
    if mx <= 2 * math.pi + 1e-6:
        out += ["euler-xyz-rad", "euler-XYZ-rad"]
    # Degrees stay candidates even when radians fit: the convention check decides from the data.
    out += ["euler-xyz-deg", "euler-XYZ-deg"]
    return out


def _poses(raw: RawPoses, form: str, order, unit, pos: np.ndarray, path) -> np.ndarray:
    """(n, 4, 4) poses in file direction from the raw field under `form` and the positions, the
    rotations not yet validated."""
    n = len(raw.pos)
    if raw.rot_kind == "matrix":
        if form not in ("matrix", None):
            fail(f"the file holds rotation matrices, the option says '{form}'", path, None,
                 "rotation")
        return se3.make_T(np.asarray(raw.rot, dtype=float).reshape(n, 3, 3), pos)
    if raw.rot_kind == "quat":
        if form not in ("quat-xyzw", "quat-wxyz"):
            fail(f"the file holds quaternions, expected --rotation quat-xyzw or quat-wxyz, got "
                 f"'{form}'", path, None, "rotation")
        q = np.asarray(raw.rot, dtype=float)
        if form == "quat-wxyz":
            q = np.concatenate([q[:, 1:], q[:, :1]], axis=1)
        nrm = np.linalg.norm(q, axis=1)
        dev = np.abs(nrm - 1.0)
        if np.any(dev > _QUAT_REPAIR):
            i = int(np.argmax(dev > _QUAT_REPAIR))
            fail(f"expected a unit quaternion, got norm {nrm[i]:.6g}", path, raw.lines[i],
                 ",".join(raw.rot_fields))
        if np.any(dev > _QUAT_SILENT):
            raw.notes.append(f"{int(np.sum(dev > _QUAT_SILENT))} quaternions renormalised (largest "
                             f"norm error {dev.max():.2g})")
        return se3.make_T(se3.so3_from_quat_xyzw(q / nrm[:, None]), pos)
    # three angles
    if form == "rotvec":
        return se3.T_from_rotvec(pos, raw.rot)
    if form == "euler":
        a = np.asarray(raw.rot, dtype=float)
        return se3.make_T(se3.so3_from_euler(order, np.radians(a) if unit == "deg" else a), pos)
    fail(f"the file holds three rotation angles, expected --rotation rotvec or "
         f"euler-<order>-deg|rad, got '{form}'", path, None, "rotation")


def _validate_rotations(R, raw: RawPoses, path) -> float:
    """Reject what is no rotation, re-orthonormalise the drift of the others: R (n, 3, 3), in
    place (the rotation block of the poses).  Returns the largest drift repaired."""
    ortho, det = se3.rotation_defects(R)
    bad = (ortho > _DRIFT_REPAIR) | (det <= 0)
    if np.any(bad):
        i = int(np.argmax(bad))
        fail(f"expected a rotation matrix (orthonormal, det +1), got |R^T R - I| = {ortho[i]:.3g}, "
             f"det = {det[i]:.4g}", path, raw.lines[i] if raw.lines else None,
             ",".join(raw.rot_fields) or None)
    if np.any(ortho > _DRIFT_SILENT):
        raw.notes.append(f"{int(np.sum(ortho > _DRIFT_SILENT))} rotation matrices re-orthonormalised "
                         f"(largest |R^T R - I| = {ortho.max():.2g})")
    se3.project_to_so3_in_place(R, (ortho, det))
    return float(ortho.max(initial=0.0))


def guess_units(pos: np.ndarray) -> tuple[str, float, str]:
    """(units, median translation norm, strength 'clear'|'weak') from translation magnitudes."""
    d = np.sqrt(np.einsum("ni,ni->n", pos, pos))
    med = float(np.median(d)) if len(d) else 0.0
    if med > _MM_ABOVE:
        return "mm", med, "clear"
    if med < _M_BELOW:
        return "m", med, "clear"
    return ("mm" if med > math.sqrt(_MM_ABOVE * _M_BELOW) else "m"), med, "weak"


def _rotation_choice(raw: RawPoses, n: int, rot_form, rotation):
    """(form name, its source, candidates): the option's form, else the format's, the columns' or
    the assumed default (replaced by the first candidate where the values rule it out)."""
    cands = rotation_candidates(raw.rot_kind, np.asarray(raw.rot).reshape(n, -1))
    if rot_form is not None:
        return rotation, "option", cands
    if raw.rot_stated == "columns":
        return raw.rot_default, "columns", cands
    if raw.rot_stated:
        return raw.rot_default, "format", cands
    form_name = raw.rot_default
    if form_name not in cands:
        plausible = not form_name.endswith("-rad") or \
            largest_magnitude(np.asarray(raw.rot)) <= 2 * math.pi + 1e-6
        if plausible:
            cands = [form_name] + cands
        else:
            form_name = cands[0]
    return form_name, "assumed", cands


def units_choice(pos: np.ndarray, units, raw: RawPoses):
    """(units, source, (guessed units, median |t| in file units, guess strength))."""
    guess = guess_units(pos)
    g_units, med, strength = guess
    if units is not None:
        return units, "option", guess
    if raw.units is not None:
        return raw.units, "format", guess
    return g_units, f"guess ({strength}: median |t| = {med:.4g} in file units)", guess


def _direction_choice(inverted, raw: RawPoses):
    """(the file holds the inverse, source): the option, else the format, else not inverted."""
    if inverted is not None:
        return bool(inverted), "option"
    if raw.inverted is not None:
        return raw.inverted, "format"
    return False, "default"


def checked_times(raw: RawPoses, p: Path):
    """(times or None, count of repeated times): `timed_rows` without the stamp model."""
    t, n_repeat, _ = timed_rows(raw, p)
    return t, n_repeat


# A step back of at most this many times the stream's own jitter is jitter (the largest of a
# 1000-frame stream's steps back is about 5 jitters where the jitter is a few periods); and a
# stream whose stamps scatter by more periods than this about a fixed rate has no rate to model.
STEP_BACK_JITTERS = 6.0
MAX_JITTER_PERIODS = 5.0


def timed_rows(raw: RawPoses, p: Path):
    """(times or None, count of repeated times, the stamp model or None).  Stamps that step back
    by at most STEP_BACK_JITTERS times the stream's own jitter are read in capture order and
    replaced by their fixed-rate model (pipeline.poses.stamps), with a note; a larger step back
    is an InputError naming its line."""
    if raw.t is None:
        return None, 0, None
    t = finite_array(raw.t, p, raw.lines, "time")
    d = np.diff(t)
    model = None
    if np.any(d < 0):
        model = fit_stamps(t)
        i = int(np.argmin(d)) + 1
        if not _jitter_explains(model, float(-d[i - 1])):
            # the first step back where nothing models the stamps, else the one beyond jitter
            i = int(np.argmax(d < 0)) + 1 if model is None else i
            fail(f"expected increasing timestamps, got {t[i]:.9g} after {t[i - 1]:.9g}", p,
                 raw.lines[i] if raw.lines else None, raw.t_field)
        raw.notes.append(
            f"timestamps step back {int(np.sum(d < 0))} times (at most "
            f"{1000 * float(-d.min()):.3g} ms), within the stream's own jitter "
            f"({1000 * model.jitter_s:.3g} ms): rows read in capture order, stamps modelled as "
            f"{model.t0_s:.6f} s + {1000 * model.period_s:.5g} ms x frame slot "
            f"({model.dropped} dropped frames)")
        t = model.t_s
        d = np.diff(t)
    n_repeat = int(np.sum(d == 0))
    if n_repeat:
        raw.notes.append(f"{n_repeat} repeated timestamps (left for deduplication)")
    return t, n_repeat, model


def _jitter_explains(model, step_back_s: float) -> bool:
    return model is not None and model.jitter_s <= MAX_JITTER_PERIODS * model.period_s and \
        step_back_s <= STEP_BACK_JITTERS * model.jitter_s


def _form_record(raw: RawPoses, kind: str, n: int, units, rotation, direction, t, n_repeat,
                 drift, stamp_model=None) -> PoseForm:
    """What was read, what was assumed, and the candidates the file leaves open.  `units`,
    `rotation`, `direction` are what the `*_choice` helpers returned."""
    u, u_source, (g_units, med, strength) = units
    form_name, rot_source, cands = rotation
    inv_flag, inv_source = direction
    return PoseForm(
        format=raw.fmt, kind=kind, holds=INVERSE_NAME[kind] if inv_flag else CANONICAL[kind],
        count=n, units=u, units_source=u_source, units_guess=g_units,
        units_guess_strength=strength, median_translation_file_units=med,
        units_candidates=(u,) if u_source in ("option", "format") or strength == "clear"
        else ("m", "mm"),
        rotation=form_name, rotation_source=rot_source, rotation_fields=tuple(raw.rot_fields),
        rotation_candidates=(form_name,) if rot_source in ("option", "format") else
        (form_name, *(c for c in cands if c != form_name)),
        rotation_alternatives=tuple(cands), inverted=inv_flag, inverted_source=inv_source,
        time_field=raw.t_field, times=t is not None, repeated_timestamps=n_repeat,
        names=raw.names is not None, max_rotation_drift=drift, notes=tuple(raw.notes),
        stamp_model=None if stamp_model is None else stamp_model.as_dict(),
        **{k: tuple(v) for k, v in raw.extra.items()})


def largest_magnitude(a: np.ndarray) -> float:
    """max |a| (0 for no entries), from the extremes: no array of magnitudes is made."""
    return max(float(a.max(initial=0.0)), -float(a.min(initial=0.0)))


def _first_row_beyond(a: np.ndarray, limit: float):
    """The first row of a (n, k) holding an entry beyond +-limit, or None.  The rows' maxima are
    taken only when the extremes say there is one."""
    if largest_magnitude(a) <= limit:
        return None
    return int(np.argmax(np.abs(a).max(axis=1) > limit))


def _check_magnitudes(pos: np.ndarray, raw: RawPoses, p: Path):
    """Finite but absurd numbers (1e300 in a position, 1e30 as an angle) are InputError, naming the
    sample's line."""
    i = _first_row_beyond(pos, _POS_LIMIT)
    if i is not None:
        fail(f"expected a translation within +-{_POS_LIMIT:g} (file units), got "
             f"{np.abs(pos[i]).max():.4g}", p, raw.lines[i] if raw.lines else None)
    if raw.rot_kind == "angles":
        rot = np.asarray(raw.rot, dtype=float).reshape(len(pos), -1)
        i = _first_row_beyond(rot, _ANGLE_LIMIT)
        if i is not None:
            fail(f"expected rotation angles within +-{_ANGLE_LIMIT:g}, got "
                 f"{np.abs(rot[i]).max():.4g}", p, raw.lines[i] if raw.lines else None,
                 ",".join(raw.rot_fields) or None)


def build_series(raw: RawPoses, p: Path, kind, units, rot_form, rotation, inverted) -> PoseSeries:
    """The typed series of `kind` from what a parser found, under the options (None: free)."""
    n = len(raw.pos)
    pos = checked_positions(raw, p)
    rot_choice = _rotation_choice(raw, n, rot_form, rotation)
    unit_choice = units_choice(pos, units, raw)
    T, drift = pose_matrices(raw, rot_choice[0], pos, UNITS[unit_choice[0]], p)
    direction = _direction_choice(inverted, raw)
    if direction[0]:
        T = se3.inv(T)
    t, n_repeat, stamp_model = timed_rows(raw, p)
    form = _form_record(raw, kind, n, unit_choice, rot_choice, direction, t, n_repeat, drift,
                        stamp_model)
    return pose_series(kind, T, t_s=t, names=raw.names, source=str(p), form=form)


def checked_positions(raw: RawPoses, p: Path) -> np.ndarray:
    """The positions (n, 3) in file units, once they and the rotation field are finite and sane."""
    if len(raw.pos) == 0:
        fail("expected at least one pose, found none", p)
    pos = finite_array(raw.pos, p, raw.lines, "position")
    if raw.rot_kind != "matrix":
        finite_array(raw.rot, p, raw.lines, "rotation")
    _check_magnitudes(pos, raw, p)
    return pos


def pose_matrices(raw: RawPoses, form_name: str, pos: np.ndarray, scale: float, p: Path):
    """(poses (n, 4, 4) in file direction, largest rotation drift repaired) of the raw field read
    as `form_name` and the positions `pos` (file units) times `scale`: rotations validated."""
    mm = _ROTATION_RE.match(form_name)
    T = _poses(raw, mm.group(1) if not mm.group(2) else "euler", mm.group(2), mm.group(3), pos, p)
    # Only matrices read from the file can drift: rotation vectors, angles and unit quaternions
    # go through closed forms that give rotations to rounding (|R^T R - I| ~ 1e-15), which no
    # threshold of the check (nor project_to_so3's 1e-14) reaches.
    drift = _validate_rotations(T[:, :3, :3], raw, p) if raw.rot_kind == "matrix" else 0.0
    if scale != 1.0:
        T[:, :3, 3] *= scale
    return T, drift
