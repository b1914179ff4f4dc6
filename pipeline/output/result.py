"""The result file `handeye.yaml`: written atomically, read back, rebuilt into typed objects.

Frames and units: `X` is `T_tcp_cam` (eye-in-hand) or `T_base_cam` (eye-to-hand), a float64 4x4 in
metres and radians; every other transform in the file is named `T_a_b` (maps points of frame b into
frame a).  Translations in the fixed `transform` block are metres, errors and uncertainties are given
in millimetres and degrees, as their key names say.

The keys `schema`, `setup`, `name`, `transform`, `uncertainty` and `time_offset_s` are a contract
(docs/result.md): outside checks read them.  Everything else describes the answer so a
reader needs nothing else: what X means in words, its inverse, every solver's answer and its distance
from the chosen one, residuals, samples used and dropped with their reasons, the intrinsics and the
board, the inputs with their hashes, software versions, and `report_data`: a reference to the file
beside it (`<stem>.report_data.json`) from which `handeye report` rebuilds the HTML report without
the original run.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import importlib.metadata
import json
import os
import platform
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from pipeline import __version__
from pipeline.core import se3
from pipeline.core.errors import InputError
from pipeline.core.fileio import SafeLoader, dump_yaml, plain, write_text_atomic
from pipeline.core.setup import Setup

SCHEMA = 1

FIXED_KEYS = ("schema", "setup", "name", "transform", "uncertainty", "time_offset_s")
TRANSFORM_KEYS = ("matrix", "translation_m", "quat_xyzw", "rotvec_rad", "ur_pose")

# setup -> (name of X, name of its inverse, X described in words).
_MEANING = {
    Setup.EYE_IN_HAND: ("T_tcp_cam", "T_cam_tcp",
                    "X = T_tcp_cam: the camera optical frame (OpenCV: x right, y down, z forward) "
                    "expressed in the robot's TCP frame; p_tcp = X @ p_cam. The camera rides on the "
                    "robot: T_base_board = T_base_tcp[i] @ X @ T_cam_board[i] for every image i."),
    Setup.EYE_TO_HAND: ("T_base_cam", "T_cam_base",
                    "X = T_base_cam: the fixed camera's optical frame (OpenCV: x right, y down, z "
                    "forward) expressed in the robot base frame; p_base = X @ p_cam. The board rides "
                    "on the robot: T_tcp_board = inv(T_base_tcp[i]) @ X @ T_cam_board[i] for every "
                    "image i."),
}


# ------------------------------------------------------------------------------------ plain data

def software_versions() -> dict:
    """Versions of what computed the answer, so a result can be replayed with the same tools (from
    the installed distributions' metadata: no package is imported for its version)."""
    out = {"handeye": __version__, "python": platform.python_version(), "numpy": np.__version__}
    for key, names in (("scipy", ("scipy",)), ("opencv", OPENCV_DISTRIBUTIONS), ("pyyaml", ("PyYAML",))):
        for name in names:
            try:
                out[key] = importlib.metadata.version(name)
                break
            except importlib.metadata.PackageNotFoundError:
                pass
    return out


# The distributions OpenCV's `cv2` module comes in.
OPENCV_DISTRIBUTIONS = ("opencv-contrib-python-headless", "opencv-contrib-python",
                        "opencv-python-headless", "opencv-python")


# ------------------------------------------------------------------------------------ the blocks

def transform_block(T: np.ndarray) -> dict:
    """The five equivalent forms of one transform (the fixed `transform` layout)."""
    T = np.array(T, dtype=float)
    se3.check_transform(T, "transform")   # validate only: the solver's digits are written as given
    return {
        "matrix": T.tolist(),
        "translation_m": T[:3, 3].tolist(),
        "quat_xyzw": se3.quat_xyzw_from_T(T).tolist(),
        "rotvec_rad": se3.rotvec_from_T(T).tolist(),
        "ur_pose": se3.ur_pose_string_from_T(T, digits=9),
    }


def _stats(values) -> dict | None:
    v = np.asarray(values if values is not None else [], dtype=float).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    return {"rms": float(np.sqrt(np.mean(v ** 2))), "median": float(np.median(v)),
            "max": float(v.max()), "count": int(v.size)}


def _get(obj, name, default=None):
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def build_result(solution, **context) -> dict:
    """The result as a plain mapping: fixed keys first, then the self-describing rest.

    `solution` is a `pipeline.solve.motions.HandEyeSolution` (or any object with its fields).
    `context` keys understood: uncertainty (dict with rotation_deg, translation_mm, method, ...),
    time_offset_s, samples (dict: count_used, count_dropped, used, dropped [{name, code, detail}],
    reasons), intrinsics (CameraModel or dict), board (BoardSpec or dict), inputs ({role: {path,
    sha256}}), pairing, refinement, reprojection_px, verdict, report_data, created_utc, influence.
    Unknown keys are kept under their own name.
    """
    ctx = dict(context)
    setup = Setup.parse(_get(solution, "setup"))
    name, inv_name, words = _MEANING[setup]
    sol_name = _get(solution, "name") or name
    if sol_name != name:
        raise InputError(f"solution names its unknown '{sol_name}' but setup '{setup}' means {name}")
    X = np.array(_get(solution, "X"), dtype=float)
    se3.check_transform(X, name)
    out = _fixed_keys(setup, name, X, ctx)
    out["meaning"] = words
    out["time_offset_meaning"] = ("t_robot = t_cam + time_offset_s; null where pairing used no times")
    out["inverse"] = {"name": inv_name, **transform_block(se3.inv(X))}
    out["method"] = _get(solution, "method")
    if "refined" in (_get(solution, "answers") or {}):
        out["method_detail"] = (f"{out['method']} closed form, polished by least squares over every "
                                f"sample's pose chain (solvers.{out['method']} keeps the closed form, "
                                f"solvers.refined is this answer, diagnostics.refinement how the "
                                f"polish went)")
    if "verdict" in ctx:
        out["verdict"] = ctx.pop("verdict")
    for key in ("advice", "integration"):
        if key in ctx:
            out[key] = ctx.pop(key)
    out["solvers"] = _solvers_block(solution, X)
    if "refinement" in ctx:
        out["reprojection_refinement"] = ctx.pop("refinement")
    out["residuals"] = _residuals_block(solution, setup, ctx.pop("reprojection_px", None))
    pairs = _get(solution, "pairs")
    out["motions"] = {"count": 0 if pairs is None else int(len(pairs))}
    out["observability"] = _get(solution, "observability")
    out["diagnostics"] = _get(solution, "diagnostics")
    _context_blocks(out, ctx)
    report_data = ctx.pop("report_data", None)
    out.update(ctx)
    if report_data is not None:
        out["report_data"] = report_data
    return plain(out)


def _fixed_keys(setup: Setup, name: str, X: np.ndarray, ctx: dict) -> dict:
    """The contract keys, in their order; pops `uncertainty` and `time_offset_s` from `ctx`."""
    unc = dict(ctx.pop("uncertainty", None) or {})
    uncertainty = {"rotation_deg": unc.pop("rotation_deg", None),
                   "translation_mm": unc.pop("translation_mm", None),
                   "method": unc.pop("method", "not estimated")}
    uncertainty.update(unc)
    t_off = ctx.pop("time_offset_s", None)
    return {"schema": SCHEMA, "setup": setup, "name": name, "transform": transform_block(X),
            "uncertainty": uncertainty, "time_offset_s": None if t_off is None else float(t_off)}


def _solvers_block(solution, X: np.ndarray) -> dict:
    """Every solver's answer and its distance from the chosen X; failures with their message."""
    answers = _get(solution, "answers") or {}
    distances = _get(solution, "distances") or {}
    solvers = {}
    for m, T in answers.items():
        if T is None:
            solvers[m] = {"matrix": None, "error": str((distances.get(m) or {}).get("error", "failed"))}
            continue
        T = np.asarray(T, dtype=float)
        d = distances.get(m) or {"rotation_deg": float(se3.rotation_error_deg(X, T)),
                                 "translation_mm": float(se3.translation_error_mm(X, T))}
        solvers[m] = {"matrix": T.tolist(), "rotation_deg_from_chosen": d.get("rotation_deg"),
                      "translation_mm_from_chosen": d.get("translation_mm")}
    diag = _get(solution, "diagnostics") or {}
    for m, msg in ((diag.get("failures") if isinstance(diag, dict) else None) or {}).items():
        solvers.setdefault(m, {"matrix": None, "error": str(msg)})
    return solvers


def _residuals_block(solution, setup: Setup, reprojection_px) -> dict:
    T_wb = _get(solution, "T_world_board")
    out = {
        "axxb_rotation_deg": _stats(_get(solution, "residual_rot_deg")),
        "axxb_translation_mm": _stats(_get(solution, "residual_trans_mm")),
        "board_constancy": {
            "name": setup.world_name,
            "matrix": None if T_wb is None else np.asarray(T_wb, dtype=float).tolist(),
            "rotation_deg": _stats(_get(solution, "board_rot_deg")),
            "translation_mm": _stats(_get(solution, "board_trans_mm")),
        },
    }
    if reprojection_px is not None:
        out["reprojection_px"] = reprojection_px
    return out


def _context_blocks(out: dict, ctx: dict) -> None:
    """samples (counts always present), pairing, influence, intrinsics, board, inputs, software,
    created_utc: moved from `ctx` into `out`."""
    smp = ctx.get("samples")
    if isinstance(smp, dict):
        smp = dict(smp)
        used = smp.get("used")
        smp.setdefault("count_used", used if isinstance(used, int) else len(used or []))
        smp.setdefault("count_dropped", len(smp.get("dropped") or []))
        ctx["samples"] = smp
    for key in ("samples", "pairing", "influence"):
        if key in ctx:
            out[key] = ctx.pop(key)
    intr = ctx.pop("intrinsics", None)
    if intr is not None:
        out["intrinsics"] = intrinsics_block(intr)
    board = ctx.pop("board", None)
    if board is not None:
        out["board"] = board_block(board)
    out["inputs"] = ctx.pop("inputs", {})
    out["software"] = ctx.pop("software", None) or software_versions()
    out["created_utc"] = ctx.pop("created_utc", None) or \
        _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def intrinsics_block(cam) -> dict:
    """CameraModel / IntrinsicsResult / dict -> {K, dist, width, height, model, rms_px, source}."""
    if isinstance(cam, dict):
        return plain(cam)
    inner = getattr(cam, "camera", None)
    extra = {}
    if inner is not None and getattr(cam, "K", None) is None:
        extra = {k: plain(getattr(cam, k)) for k in ("per_view_rms_px", "rejected", "std", "coverage", "coverage_grid", "iterations")
                 if hasattr(cam, k)}
        cam = inner
    K = np.asarray(_get(cam, "K"), dtype=float)
    blk = {"K": K.tolist(), "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
           "cy": float(K[1, 2]), "dist": np.asarray(_get(cam, "dist"), dtype=float).ravel().tolist(),
           "width": _get(cam, "width"), "height": _get(cam, "height"),
           "model": _get(cam, "model", None) or _get(cam, "model_name", None),
           "rms_px": _get(cam, "rms_px")}
    blk.update(extra)
    return plain(blk)


def board_block(board) -> dict:
    if isinstance(board, dict):
        return plain(board)
    if dataclasses.is_dataclass(board):
        d = {}
        for f in dataclasses.fields(board):
            v = getattr(board, f.name)
            # A BoardSpec may hold OpenCV objects (dictionary, board); those are not data.
            if isinstance(v, (str, int, float, bool, type(None), list, tuple, dict, np.ndarray,
                              np.generic, Path)):
                d[f.name] = plain(v)
        return d
    return {"description": str(board)}


def write_result(path: str | os.PathLike, solution, **context) -> Path:
    """Write `handeye.yaml` atomically (temp file in the same folder, then os.replace).

    The whole document is serialised before the file is opened, so a failure while building it
    leaves the previous file (or no file) untouched.  Returns the path written.
    """
    path = Path(path)
    write_result_document(path, solution, **context)
    return path


def write_result_document(path: str | os.PathLike, solution, **context) -> dict:
    """`write_result`, returning the document as written: what `read_result` reads back from
    the file (plain data round-trip YAML exactly), without parsing it again."""
    doc = build_result(solution, **context)     # plain already
    rd = doc.pop("report_data", None)
    if rd is not None:
        doc["report_data"] = _write_report_data(Path(path), rd)
    text = ("# handeye result: see 'meaning'. Fixed keys: schema, setup, name, transform, uncertainty,"
            " time_offset_s.\n") + dump_yaml(doc)
    write_text_atomic(path, text)
    return doc


REPORT_DATA_SUFFIX = ".report_data.json"


def report_data_path(result_path: Path) -> Path:
    """`<result stem>.report_data.json` beside the result."""
    return Path(result_path).with_name(Path(result_path).stem + REPORT_DATA_SUFFIX)


def _write_report_data(result_path: Path, rd: dict) -> dict:
    """The report's bulk data into its own file beside the result; the reference the result keeps."""
    text = json.dumps(rd, separators=(",", ":"), allow_nan=False, default=str)
    target = report_data_path(result_path)
    write_text_atomic(target, text)
    return {"file": target.name, "sha256": hashlib.sha256(text.encode("utf-8")).hexdigest(),
            "what": "per-sample rows, residuals and bootstrap samples the report draws; "
                    "rebuilt by the run, not a contract"}


def load_report_data(data: dict, result_path: Path | None) -> dict | None:
    """The result's report data: read from the file its `report_data` names (beside the result),
    or given inline (results written before the split); None when there is none to be found."""
    rd = data.get("report_data")
    if not isinstance(rd, dict) or "file" not in rd:
        return rd
    name = str(rd["file"])
    if result_path is None or not name or Path(name).name != name:
        return None                  # only a plain file name beside the result is read
    target = Path(result_path).with_name(name)
    try:
        return json.loads(target.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeError):
        return None


# ------------------------------------------------------------------------------------ reading back

def read_result(path: str | os.PathLike) -> dict:
    """The result file as a mapping, after checking its schema and fixed keys."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read result file: {exc.strerror}", path=str(path)) from None
    try:
        data = yaml.load(text, Loader=SafeLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise InputError(f"expected YAML, got a syntax error ({getattr(exc, 'problem', exc)})",
                         path=str(path), line=None if mark is None else mark.line + 1) from None
    if not isinstance(data, dict):
        raise InputError("expected a mapping with the handeye result keys", path=str(path))
    for k in FIXED_KEYS:
        if k not in data:
            raise InputError("expected a handeye result key", path=str(path), field=k)
    if data["schema"] != SCHEMA:
        raise InputError(f"expected schema {SCHEMA}, got {data['schema']!r}", path=str(path),
                         field="schema")
    tr = data["transform"]
    for k in TRANSFORM_KEYS:
        if not isinstance(tr, dict) or k not in tr:
            raise InputError("expected a transform form", path=str(path), field=f"transform.{k}")
    return data


@dataclass(frozen=True)
class HandEyeResult:
    """What a result file says, typed: enough to print a summary and rebuild the report."""

    setup: Setup
    name: str
    X: np.ndarray
    method: str | None
    uncertainty: dict
    time_offset_s: float | None
    answers: dict = field(default_factory=dict)         # method -> 4x4 (None when it failed)
    distances: dict = field(default_factory=dict)       # method -> {rotation_deg, translation_mm}
    residuals: dict = field(default_factory=dict)
    verdict: dict | None = None
    samples: dict | None = None
    intrinsics: dict | None = None
    board: dict | None = None
    inputs: dict = field(default_factory=dict)
    report_data: dict | None = None
    raw: dict = field(default_factory=dict)
    source: str | None = None

    def __post_init__(self):
        X = np.array(self.X, dtype=float)
        se3.check_transform(X, self.name)   # validates; the stored digits are kept as written
        object.__setattr__(self, "X", X)
        object.__setattr__(self, "setup", Setup.parse(self.setup))

    @property
    def X_inv(self) -> np.ndarray:
        return se3.inv(self.X)


def check_consistency(data: dict, tol_m: float = 1e-8, tol_rad: float = 1e-7) -> None:
    """Every form in `transform` (and `inverse`) describes the same transform; raises InputError."""
    def one(block, where, T_expect=None):
        try:
            return forms_agree(block, where, T_expect)
        except (KeyError, TypeError, ValueError) as exc:   # a form missing or not numbers
            key = exc.args[0] if isinstance(exc, KeyError) else "matrix"
            raise InputError(f"expected the forms {', '.join(TRANSFORM_KEYS)} as numbers "
                             f"({type(exc).__name__}: {exc})", field=f"{where}.{key}") from None

    def forms_agree(block, where, T_expect):
        T = se3.check_transform(block["matrix"], f"{where}.matrix")
        if T_expect is not None and (se3.translation_error_mm(T_expect, T) > tol_m * 1e3 or
                                     np.radians(se3.rotation_error_deg(T_expect, T)) > tol_rad):
            raise InputError("expected the inverse of transform.matrix", field=f"{where}.matrix")
        forms = {
            "translation_m": se3.make_T(T[:3, :3], np.asarray(block["translation_m"], float)),
            "quat_xyzw": se3.T_from_quat_xyzw(T[:3, 3], block["quat_xyzw"]),
            "rotvec_rad": se3.T_from_rotvec(T[:3, 3], block["rotvec_rad"]),
            "ur_pose": se3.T_from_ur_pose_string(block["ur_pose"]),
        }
        for k, Tk in forms.items():
            # ur_pose is printed with 9 decimals: compare it at that resolution.
            tm, tr = (1e-8, 2e-8) if k == "ur_pose" else (tol_m, tol_rad)
            if (se3.translation_error_mm(T, Tk) > tm * 1e3 * 1.01 or
                    np.radians(se3.rotation_error_deg(T, Tk)) > max(tr, 1e-7)):
                raise InputError(f"{where}.{k} disagrees with {where}.matrix", field=f"{where}.{k}")
        return T

    T = one(data["transform"], "transform")
    if "inverse" in data:
        one(data["inverse"], "inverse", se3.inv(T))


def load_result(path: str | os.PathLike, check: bool = True) -> HandEyeResult:
    """Read `handeye.yaml` back into a `HandEyeResult` (matrix forms cross-checked when `check`)."""
    data = read_result(path)
    if check:
        check_consistency(data)
    return result_from_dict(data, source=str(path))


def result_from_dict(data: dict, source: str | None = None) -> HandEyeResult:
    answers, distances = {}, {}
    for m, s in (data.get("solvers") or {}).items():
        answers[m] = None if s.get("matrix") is None else np.asarray(s["matrix"], dtype=float)
        distances[m] = {"rotation_deg": s.get("rotation_deg_from_chosen"),
                        "translation_mm": s.get("translation_mm_from_chosen")}
        if s.get("error"):
            distances[m]["error"] = s["error"]
    return HandEyeResult(
        setup=data["setup"], name=data["name"],
        X=np.asarray(data["transform"]["matrix"], dtype=float),
        method=data.get("method"), uncertainty=dict(data.get("uncertainty") or {}),
        time_offset_s=data.get("time_offset_s"), answers=answers, distances=distances,
        residuals=data.get("residuals") or {}, verdict=data.get("verdict"),
        samples=data.get("samples"), intrinsics=data.get("intrinsics"), board=data.get("board"),
        inputs=data.get("inputs") or {}, report_data=load_report_data(data, source), raw=data,
        source=source)
