"""The whole pipeline: board -> detect -> intrinsics -> board poses -> robot poses -> pair/dedup ->
solve -> uncertainty -> refinement -> result -> report, each stage's product kept in OUT_DIR.

Frames and units (conventions.md): robot samples `T_base_tcp`, board poses `T_cam_board`, metres and
radians; eye-in-hand `X = T_tcp_cam` with a constant `T_base_board`, eye-to-hand `X = T_base_cam`
with a constant `T_tcp_board` (named `T_world_board` where either is meant).  Pixels in `_px`
fields, times in seconds.

Reruns: every stage has a key, the sha256 of what it depends on (input file hashes, options, and
the keys of the stages before it).  `stages.json` in OUT_DIR records, per stage, the key and the
sha256 of each product file; a stage whose key and products still match is loaded instead of
recomputed, and the run's log says `reused`.  Products and the log are written atomically as each
stage finishes, so a killed run loses at most the stage it was in (detection keeps its per-image
cache even inside that stage).

The pure cores here (`chain_reprojection`, `refine_reprojection`, `board_constancy`) take arrays and return arrays; `run_calibration` is the shell that reads and
writes files.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np
import yaml

from pipeline.core import se3
from pipeline.core.errors import DetectionError, HandEyeError, InputError, SolveError
from pipeline.output.result import dump_yaml, plain, sha256_file, write_result, write_text_atomic

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
PAIR_BY = ("index", "name", "time")
# Used when the requested solver cannot determine X but the motions do (see the solve stage).
FALLBACK_METHOD = "kronecker"
THUMBNAILS = "thumbnails.json"   # in OUT_DIR, beside the result: the report's photo thumbnails


# ------------------------------------------------------------------------------------- config

@dataclass(frozen=True)
class CalibrationConfig:
    """One calibration, paths absolute.  `camera_poses` replaces images for pose-pairs-only sets."""

    setup: str
    robot_poses: dict                 # {path, units, rotation, inverted, time_column}
    images: Path | None = None
    board: Any = None                 # board YAML path or inline mapping
    camera: Path | None = None
    camera_poses: dict | None = None  # {path, units, rotation, inverted, time_column}
    image_times: Path | None = None
    pair_by: str | None = None        # None: by name where the robot file has names, else time, else index
    method: str = "new-mean"
    ground_truth: Path | None = None
    name: str = "calibration"
    thresholds: dict = field(default_factory=dict)
    bootstrap_count: int = 200
    seed: int = 0
    refine: bool = True
    intrinsics_model: str = "radtan5"
    dedup: dict = field(default_factory=dict)   # near-identical pose limits
    source: Path | None = None

    def __post_init__(self):
        if self.setup not in ("eye-in-hand", "eye-to-hand"):
            raise InputError(f"expected 'eye-in-hand' or 'eye-to-hand', got '{self.setup}'",
                             path=_s(self.source), field="setup")
        if self.pair_by is not None and self.pair_by not in PAIR_BY:
            raise InputError(f"expected one of {', '.join(PAIR_BY)}, got '{self.pair_by}'",
                             path=_s(self.source), field="pair_by")
        if self.images is None and self.camera_poses is None:
            raise InputError("expected 'images' (a folder of photos) or 'camera_poses' (a pose file)",
                             path=_s(self.source), field="images")
        if self.images is not None and self.board is None:
            raise InputError("expected a board (path or mapping) to detect in the images",
                             path=_s(self.source), field="board")
        if self.bootstrap_count < 0:
            raise InputError("expected a count >= 0", path=_s(self.source), field="bootstrap.count")


def _s(p):
    return None if p is None else str(p)


_CONFIG_KEYS = {"setup", "images", "board", "camera", "robot_poses", "camera_poses", "image_times",
                "pair_by", "method", "ground_truth", "name", "thresholds", "bootstrap", "refine",
                "intrinsics_model", "dedup", "notes", "description"}


def _pose_spec(value, base: Path, src: Path | None, fld: str) -> dict:
    if isinstance(value, (str, os.PathLike)):
        value = {"path": str(value)}
    if not isinstance(value, dict) or "path" not in value:
        raise InputError("expected a path or a mapping {path, units, rotation, inverted, time_column}",
                         path=_s(src), field=fld)
    bad = set(value) - {"path", "units", "rotation", "inverted", "time_column"}
    if bad:
        raise InputError(f"unknown key '{sorted(bad)[0]}'; expected path, units, rotation, inverted, "
                         f"time_column", path=_s(src), field=fld)
    out = {"path": (base / str(value["path"])).resolve(), "units": value.get("units"),
           "rotation": value.get("rotation"), "inverted": value.get("inverted"),
           "time_column": value.get("time_column")}
    if not out["path"].exists():
        raise InputError(f"expected an existing file, '{out['path']}' does not exist", path=_s(src),
                         field=fld)
    return out


def config_from_mapping(data: dict, base_dir: Path, source: Path | None = None) -> CalibrationConfig:
    """A parsed config mapping (paths relative to `base_dir`) -> CalibrationConfig."""
    if not isinstance(data, dict):
        raise InputError("expected a mapping of calibration settings", path=_s(source))
    bad = sorted(set(data) - _CONFIG_KEYS)
    if bad:
        raise InputError(f"unknown key '{bad[0]}'; expected some of {', '.join(sorted(_CONFIG_KEYS))}",
                         path=_s(source), field=bad[0])
    for k in ("setup", "robot_poses"):
        if data.get(k) is None:
            raise InputError("expected this key", path=_s(source), field=k)

    def path_of(key):
        v = data.get(key)
        if v is None:
            return None
        p = (base_dir / str(v)).resolve()
        if not p.exists():
            raise InputError(f"expected an existing path, '{p}' does not exist", path=_s(source),
                             field=key)
        return p

    board = data.get("board")
    if isinstance(board, str):
        board = path_of("board")
    boot = data.get("bootstrap") or {}
    if not isinstance(boot, dict):
        raise InputError("expected a mapping {count, seed}", path=_s(source), field="bootstrap")
    name = data.get("name") or (source.parent.name if source is not None and source.name in (
        "config.yaml", "config.yml") else (source.stem if source is not None else "calibration"))
    return CalibrationConfig(
        setup=data["setup"],
        robot_poses=_pose_spec(data["robot_poses"], base_dir, source, "robot_poses"),
        images=path_of("images"), board=board, camera=path_of("camera"),
        camera_poses=None if data.get("camera_poses") is None else
        _pose_spec(data["camera_poses"], base_dir, source, "camera_poses"),
        image_times=path_of("image_times"), pair_by=data.get("pair_by"),
        method=str(data.get("method") or "new-mean"), ground_truth=path_of("ground_truth"),
        name=str(name), thresholds=dict(data.get("thresholds") or {}),
        bootstrap_count=int(boot.get("count", 200)), seed=int(boot.get("seed", 0)),
        refine=bool(data.get("refine", True)),
        intrinsics_model=str(data.get("intrinsics_model") or "radtan5"),
        dedup=dict(data.get("dedup") or {}), source=source)


def load_config(path: str | os.PathLike) -> CalibrationConfig:
    """Read a calibration config YAML (or a session folder holding `config.yaml`)."""
    path = Path(path)
    if path.is_dir():
        path = path / "config.yaml"
    from pipeline.output.result import SafeLoader    # libyaml's safe loader where present

    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=SafeLoader)
    except OSError as exc:
        raise InputError(f"cannot read config: {exc.strerror}", path=str(path)) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise InputError(f"expected YAML ({getattr(exc, 'problem', exc)})", path=str(path),
                         line=None if mark is None else mark.line + 1) from None
    return config_from_mapping(data, path.parent.resolve(), source=path.resolve())


def is_config_file(path: Path) -> bool:
    """A YAML file that looks like a calibration config (not a board, camera or result file)."""
    if path.suffix.lower() not in (".yaml", ".yml") or not path.is_file():
        return False
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError, UnicodeError):
        return False
    return isinstance(data, dict) and "setup" in data and "robot_poses" in data


def has_images(folder: Path) -> bool:
    return any(p.suffix.lower() in IMAGE_EXTS for p in folder.iterdir() if p.is_file())


def find_configs(folder: Path) -> list[Path]:
    """Configs of a batch folder: its config-like YAML files, and per subfolder its config.yaml or,
    lacking one, the subfolder's own config-like YAML files (one level down, e.g. examples/real)."""
    out = [p for p in sorted(folder.iterdir()) if is_config_file(p)]
    for sub in sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")):
        main = next((sub / n for n in ("config.yaml", "config.yml") if is_config_file(sub / n)), None)
        if main is not None:
            out.append(main)
        else:
            out.extend(p for p in sorted(sub.iterdir()) if is_config_file(p))
    return out


# ------------------------------------------------------------------------------------ stage log

def sha256_path(path) -> str:
    """sha256 of a file, or of a folder's file names and contents (one-pose-per-file folders)."""
    p = Path(path)
    if not p.is_dir():
        return sha256_file(p)
    h = hashlib.sha256()
    for f in sorted(q for q in p.iterdir() if q.is_file()):
        h.update(f.name.encode() + b"\0" + sha256_file(f).encode())
    return h.hexdigest()


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(plain(list(parts)), sort_keys=True).encode()).hexdigest()


class StageLog:
    """`stages.json`: per stage its key and product hashes; `events` says what this run did."""

    def __init__(self, out_dir: Path):
        self.path = out_dir / "stages.json"
        self.out_dir = out_dir
        try:
            self.data = json.loads(self.path.read_text())
            if not isinstance(self.data.get("stages"), dict):
                raise ValueError
        except (OSError, ValueError):
            self.data = {"stages": {}}
        self.events: dict[str, str] = {}
        self.seconds: dict[str, float] = {}

    def valid(self, name: str, key: str) -> bool:
        rec = self.data["stages"].get(name)
        if not rec or rec.get("key") != key:
            return False
        for rel, h in (rec.get("products") or {}).items():
            p = self.out_dir / rel
            if not p.exists() or sha256_file(p) != h:
                return False
        return True

    def reused(self, name: str):
        self.events[name] = "reused"
        self._save()

    def done(self, name: str, key: str, products: list[str], seconds: float):
        self.data["stages"][name] = {
            "key": key, "products": {rel: sha256_file(self.out_dir / rel) for rel in products},
            "seconds": round(float(seconds), 4),
            "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        self.events[name] = "computed"
        self.seconds[name] = float(seconds)
        self._save()

    def _save(self):
        self.data["last_run"] = dict(self.events)
        # No fsync for the log and the stage products (only for the result and the report): a
        # killed process loses nothing once os.replace has run, and after a power cut a product
        # that did not reach the disk fails its sha256 here and is recomputed.
        write_text_atomic(self.path, json.dumps(self.data, indent=1, sort_keys=True), fsync=False)


def _write_yaml(path: Path, data: dict):
    write_text_atomic(path, dump_yaml(data), fsync=False)


def _read_yaml(path: Path):
    from pipeline.output.result import SafeLoader

    return yaml.load(path.read_text(encoding="utf-8"), Loader=SafeLoader)


# ------------------------------------------------------------------------------------ progress

class Progress:
    """Progress bars on stderr (rich) when enabled; a no-op otherwise."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._p = None
        if enabled:
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress as RP, TextColumn,
                                       TimeElapsedColumn)
            from rich.console import Console

            self._p = RP(TextColumn("{task.description:<14}"), BarColumn(), MofNCompleteColumn(),
                         TimeElapsedColumn(), console=Console(stderr=True), transient=True)

        self._live = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()

    def stop(self):
        """End the bars (before another stage shows its own: rich allows one live display)."""
        if self._p is not None and self._live:
            self._p.stop()
            self._live = False

    def task(self, description: str, total: int) -> Callable[[], None]:
        if self._p is None:
            return lambda: None
        if not self._live:
            self._p.start()
            self._live = True
        tid = self._p.add_task(description, total=total)
        return lambda: self._p.advance(tid)


# ------------------------------------------------------------------------------------ pure cores

def reason_category(reason: str) -> str:
    """"blurred (variance 3.1 < 20): no board" -> "blurred": the words before any figures."""
    head = str(reason).split(":", 1)[0]
    return head.split(" (", 1)[0].strip() or "dropped"


def count_categories(reasons) -> dict:
    out: dict[str, int] = {}
    for r in reasons:
        if r is not None:
            k = reason_category(r)
            out[k] = out.get(k, 0) + 1
    return out


def world_board(T_base_tcp: np.ndarray, T_cam_board: np.ndarray, X: np.ndarray, setup: str):
    """Per-sample `T_base_board` (eye-in-hand) or `T_tcp_board` (eye-to-hand) implied by X."""
    T_r = T_base_tcp if setup == "eye-in-hand" else se3.inv(T_base_tcp)
    return T_r @ X @ T_cam_board


def mean_pose(T: np.ndarray) -> np.ndarray:
    """Chordal mean: projected mean rotation, mean translation (for nearly equal poses)."""
    return se3.make_T(se3.project_to_so3(np.mean(T[:, :3, :3], axis=0)), np.mean(T[:, :3, 3], axis=0))


def board_constancy(T_base_tcp, T_cam_board, X, setup):
    """(mean world-board pose, per-sample rotation deg, translation mm from it)."""
    W = world_board(T_base_tcp, T_cam_board, X, setup)
    M = mean_pose(W)
    return M, se3.rotation_error_deg(M, W), se3.translation_error_mm(M, W)


def predicted_T_cam_board(T_base_tcp, X, T_world_board, setup):
    """`T_cam_board` the chain predicts: inv(X) @ inv(T_r) @ T_world_board, T_r as in world_board."""
    T_r = T_base_tcp if setup == "eye-in-hand" else se3.inv(T_base_tcp)
    return se3.inv(X) @ se3.inv(T_r) @ T_world_board


def chain_reprojection(camera, object_points, corners_px, T_base_tcp, X, T_world_board, setup):
    """Per-sample RMS (px) of board corners reprojected through robot pose, X and the board pose."""
    T_pred = predicted_T_cam_board(T_base_tcp, X, T_world_board, setup)
    out = np.full(len(T_pred), np.nan)
    for i, (obj, uv) in enumerate(zip(object_points, corners_px)):
        if obj is None or len(obj) == 0:
            continue
        pc = obj @ T_pred[i, :3, :3].T + T_pred[i, :3, 3]
        if np.any(pc[:, 2] <= 0):
            continue
        d = camera.project(pc) - uv
        out[i] = float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))
    return out


def intrinsics_draws(camera, std: dict, detections: list, T_cam_board: np.ndarray):
    """A `camera_poses(rng, idx)` hook for the bootstrap: board poses of the images `idx`
    re-estimated under intrinsics drawn from their standard deviations (fx, fy, cx, cy,
    independent normal; distortion held, its coefficients being strongly correlated).

    An error in the principal point tilts every ray alike and goes straight into the rotation of
    X; resampling images cannot see it, this can.  Returns None when no spread is known.

    The re-estimate is the first-order update of each view's PnP minimum (the implicit-function
    theorem on the reprojection least squares): d(rvec, tvec) = -(J_p^T J_p)^-1 J_p^T J_k dk with
    J_p, J_k the reprojection Jacobians in the pose and in (fx, fy, cx, cy) from cv2.projectPoints,
    computed once per view.  The draws are a few pixels on a focal length of hundreds, where the
    update agrees with a full re-run of PnP to second order in dk/f.  Fisheye models, whose
    projection OpenCV differentiates elsewhere, re-run PnP per draw.
    """
    from dataclasses import replace as dc_replace
    from pipeline.images.board_pose import estimate_board_pose

    sig = np.array([float((std or {}).get(k) or 0.0) for k in ("fx", "fy", "cx", "cy")])
    if not np.any(sig > 0):
        return None
    K0 = np.asarray(camera.K, float)
    T_cam_board = np.asarray(T_cam_board, float)

    if getattr(camera, "model", None) != "fisheye":
        import cv2

        rv0 = se3.rotvec_from_T(T_cam_board)                 # (n, 3)
        tv0 = T_cam_board[:, :3, 3]
        S = np.zeros((len(detections), 6, 4))
        dist = np.asarray(camera.dist, float)
        for i, d in enumerate(detections):
            obj = np.asarray(d.object_points_m, float).reshape(-1, 3)
            _, J = cv2.projectPoints(obj, rv0[i], tv0[i], K0, dist)
            Jp, Jk = J[:, :6], J[:, 6:10]                    # rvec, tvec | fx, fy, cx, cy
            S[i] = -np.linalg.lstsq(Jp, Jk, rcond=None)[0]

        def draw(rng, idx):
            dk = rng.normal(0.0, 1.0, 4) * sig
            dp = S[idx] @ dk                                 # (m, 6)
            return se3.T_from_rotvec(tv0[idx] + dp[:, 3:], rv0[idx] + dp[:, :3])

        return draw

    def draw(rng, idx):
        d = rng.normal(0.0, 1.0, 4) * sig
        K = K0.copy()
        K[0, 0] += d[0]
        K[1, 1] += d[1]
        K[0, 2] += d[2]
        K[1, 2] += d[3]
        cam = dc_replace(camera, K=K)
        out = np.empty((len(idx), 4, 4))
        for j, i in enumerate(idx):
            p = estimate_board_pose(detections[i], cam)
            out[j] = p.T_cam_board if p.ok and p.T_cam_board is not None else T_cam_board[i]
        return out

    return draw


def refine_reprojection(camera, object_points, corners_px, T_base_tcp, X0, T_world_board0, setup,
                        f_scale_px: float = 1.0):
    """Least squares over X and the board pose minimising corner reprojection error (robust).

    Robot poses and intrinsics are held fixed.  Returns a dict with X, T_world_board, RMS before and
    after (px), and the cost evaluations.
    """
    from scipy.optimize import least_squares

    T_r = T_base_tcp if setup == "eye-in-hand" else se3.inv(T_base_tcp)
    T_r_inv = se3.inv(T_r)
    obj = [np.asarray(o, float).reshape(-1, 3) for o in object_points]
    # Every image's corners in one array (with the image each came from), projected in one call
    # per evaluation: the same residual, image by image, as a loop over the images would give.
    which = np.concatenate([np.full(len(o), i) for i, o in enumerate(obj)]).astype(int)
    obj_all = np.concatenate(obj)
    uv_all = np.concatenate([np.asarray(c, float).reshape(-1, 2) for c in corners_px])

    def residual(p):
        X = X0 @ se3.se3_exp(p[:6])
        W = T_world_board0 @ se3.se3_exp(p[6:])
        T_pred = se3.inv(X) @ T_r_inv @ W
        pc = np.einsum("nij,nj->ni", T_pred[which, :3, :3], obj_all) + T_pred[which, :3, 3]
        pc[:, 2] = np.maximum(pc[:, 2], 1e-6)
        return (camera.project(pc) - uv_all).ravel()

    r0 = residual(np.zeros(12))
    sol = least_squares(residual, np.zeros(12), loss="soft_l1", f_scale=f_scale_px, x_scale="jac",
                        method="trf", max_nfev=200)
    r1 = sol.fun
    X = X0 @ se3.se3_exp(sol.x[:6])
    return {"X": X, "T_world_board": T_world_board0 @ se3.se3_exp(sol.x[6:]),
            "rms_before_px": float(np.sqrt(np.mean(r0 ** 2) * 2)),
            "rms_after_px": float(np.sqrt(np.mean(r1 ** 2) * 2)),
            "evaluations": int(sol.nfev), "status": int(sol.status), "message": str(sol.message)}


# ------------------------------------------------------------------------------------ the shell

@dataclass
class CalibrationRun:
    config: CalibrationConfig
    out_dir: Path
    result_path: Path
    report_path: Path | None
    result: dict
    verdict: dict
    stages: dict                      # stage -> "computed" | "reused"
    seconds: float = 0.0
    ground_truth_error: dict | None = None


def _image_files(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise InputError("expected a folder of images", path=str(folder))
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise DetectionError(f"{folder}: no images ({', '.join(IMAGE_EXTS)}) in the folder")
    return files


def _detections_stage(cfg, out_dir, log, board, prog, progress):
    from pipeline.images import detect as det_mod
    from pipeline.images.board import board_key

    files = _image_files(cfg.images)
    from pipeline import __version__

    settings = (plain(getattr(det_mod, "DetectorSettings")().to_dict())
                if hasattr(det_mod, "DetectorSettings") else None)
    product = "detections.json"
    t0 = time.perf_counter()
    hashes = None
    if log.data["stages"].get("detect") is not None:
        # Something to reuse: the images' hashes decide whether it still fits.
        hashes = {p.name: sha256_file(p) for p in files}
        key = _key("detect", board_key(board), hashes, __version__, settings)
        if log.valid("detect", key):
            dets = det_mod.read_detections(out_dir / product)
            log.reused("detect")
            return list(dets), key, hashes
    dets = det_mod.detect_folder(cfg.images, board, cache_dir=out_dir / "cache",
                                 progress=progress)
    if hashes is None:
        # Cold run: the detector hashed every file it read (sha256 of the bytes), so the key
        # needs no second pass over the images; any image it did not report is hashed here.
        got = {d.image: d.sha256 for d in dets if isinstance(getattr(d, "sha256", None), str)
               and len(d.sha256) == 64}
        hashes = {p.name: got.get(p.name) or sha256_file(p) for p in files}
        key = _key("detect", board_key(board), hashes, __version__, settings)
    det_mod.write_detections(out_dir / product, dets, board)
    # The report's thumbnails, made by the detector from the pixels it decoded (the report falls
    # back to decoding the photos where this file or an image's entry is missing).
    det_mod.write_thumbnails(out_dir / THUMBNAILS, dets)
    log.done("detect", key, [product, THUMBNAILS], time.perf_counter() - t0)
    return list(dets), key, hashes


def _camera_from_block(b: dict):
    from pipeline.images.intrinsics import CameraModel

    return CameraModel(np.asarray(b["K"], float), np.asarray(b["dist"], float), b.get("width"),
                       b.get("height"), b.get("model") or "radtan5", b.get("rms_px"))


def _intrinsics_stage(cfg, out_dir, log, dets, det_key):
    from pipeline.images.intrinsics import calibrate_intrinsics, read_camera, write_camera
    from pipeline.output.result import intrinsics_block

    if cfg.camera is not None:
        cam = read_camera(cfg.camera)
        block = intrinsics_block(cam)
        block["source"] = str(cfg.camera)
        return cam, block, _key("camera", sha256_file(cfg.camera))
    key = _key("intrinsics", det_key, cfg.intrinsics_model)
    if log.valid("intrinsics", key):
        block = _read_yaml(out_dir / "intrinsics.yaml")
        log.reused("intrinsics")
        return _camera_from_block(block), block, key
    t0 = time.perf_counter()
    res = calibrate_intrinsics(dets, model=cfg.intrinsics_model)
    block = intrinsics_block(res)
    block["source"] = "estimated from the detections"
    _write_yaml(out_dir / "intrinsics.yaml", block)
    write_camera(out_dir / "camera.yaml", res.camera)
    log.done("intrinsics", key, ["intrinsics.yaml", "camera.yaml"], time.perf_counter() - t0)
    return res.camera, block, key


def _board_poses_stage(cfg, out_dir, log, dets, camera, key_in):
    from pipeline.images.board_pose import estimate_board_poses

    key = _key("board_poses", key_in)
    product = "board_poses.yaml"
    if log.valid("board_poses", key):
        rows = _read_yaml(out_dir / product)["poses"]
        log.reused("board_poses")
    else:
        t0 = time.perf_counter()
        poses = estimate_board_poses(dets, camera)
        rows = [{"image": p.image, "ok": bool(p.ok), "reason": p.reason, "rms_px": p.rms_px,
                 "ambiguous": bool(p.ambiguous),
                 "T_cam_board": None if p.T_cam_board is None else np.asarray(p.T_cam_board).tolist()}
                for p in poses]
        _write_yaml(out_dir / product, {"frames": "T_cam_board: board frame into camera optical "
                                                  "frame, metres", "poses": rows})
        log.done("board_poses", key, [product], time.perf_counter() - t0)
    for r in rows:
        if r["T_cam_board"] is not None:
            r["T_cam_board"] = np.asarray(r["T_cam_board"], float)
    return rows, key


def _read_pose_spec(spec: dict, kind: str):
    from pipeline.poses.readers import read_poses

    return read_poses(spec["path"], kind=kind, units=spec.get("units"), rotation=spec.get("rotation"),
                      inverted=spec.get("inverted"), time_column=spec.get("time_column"))


def _solution_to_plain(sol) -> dict:
    names = ("setup", "name", "X", "method", "answers", "distances", "pairs", "residual_rot_deg",
             "residual_trans_mm", "T_world_board", "board_rot_deg", "board_trans_mm",
             "observability", "diagnostics")
    return {n: plain(getattr(sol, n, None)) for n in names}


def _solution_from_plain(d: dict):
    arr = lambda v: None if v is None else np.asarray(v, float)  # noqa: E731
    ns = dict(d)
    for k in ("X", "T_world_board", "residual_rot_deg", "residual_trans_mm", "board_rot_deg",
              "board_trans_mm"):
        ns[k] = arr(d.get(k))
    ns["pairs"] = None if d.get("pairs") is None else np.asarray(d["pairs"], int)
    ns["answers"] = {m: arr(T) for m, T in (d.get("answers") or {}).items()}
    return SimpleNamespace(**ns)


def _ground_truth(path: Path, X: np.ndarray, setup: str) -> dict:
    gt = _read_yaml(path)
    if not isinstance(gt, dict) or "matrix" not in gt:
        raise InputError("expected a ground-truth mapping with 'matrix'", path=str(path),
                         field="matrix")
    if gt.get("setup") not in (None, setup):
        raise InputError(f"ground truth is for setup '{gt.get('setup')}', the config says '{setup}'",
                         path=str(path), field="setup")
    T = se3.check_transform(gt["matrix"], "ground_truth.matrix")
    return {"path": str(path), "kind": str(gt.get("kind") or "ground truth"), "matrix": T.tolist(),
            "rotation_deg": float(se3.rotation_error_deg(T, X)),
            "translation_mm": float(se3.translation_error_mm(T, X))}


def run_calibration(cfg: CalibrationConfig, out_dir: str | os.PathLike, progress: bool = False,
                    echo: Callable[[str], None] | None = None, report: bool = True) -> CalibrationRun:
    """Run (or resume) one calibration into `out_dir`; returns what it produced."""
    from pipeline.assess.verdict import Thresholds, judge
    from pipeline.assess import uncertainty as unc_mod

    t_start = time.perf_counter()
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    log = StageLog(out_dir)
    say = echo or (lambda s: None)
    thresholds = Thresholds.from_mapping(cfg.thresholds)
    inputs: dict[str, dict] = {}
    if cfg.source is not None:
        inputs["config"] = {"path": str(cfg.source), "sha256": sha256_file(cfg.source)}

    with Progress(progress) as prog:
        # ---- robot poses (fast: read every run, hashed for the keys downstream)
        robot = _read_pose_spec(cfg.robot_poses, "robot")
        robot_hash = sha256_path(cfg.robot_poses["path"])
        inputs["robot_poses"] = {"path": str(cfg.robot_poses["path"]), "sha256": robot_hash,
                                 "form": plain(robot.form)}
        robot_key = _key("robot", robot_hash, {k: v for k, v in cfg.robot_poses.items() if k != "path"})

        dets, board, camera, intr_block = None, None, None, None
        det_by_name: dict = {}
        if cfg.images is not None:
            from pipeline.images.board import board_to_dict, load_board

            board = load_board(cfg.board) if not isinstance(cfg.board, dict) else \
                load_board(cfg.board, base_dir=cfg.source.parent if cfg.source else None)
            if not isinstance(cfg.board, dict):
                inputs["board"] = {"path": str(cfg.board), "sha256": sha256_file(cfg.board)}
            _write_yaml(out_dir / "board.yaml", board_to_dict(board))
            say("detecting the board in the images")
            dets, det_key, hashes = _detections_stage(cfg, out_dir, log, board, prog, progress)
            inputs["images"] = {"path": str(cfg.images), "count": len(hashes), "sha256": hashes}
            det_by_name = {d.image: d for d in dets}
            if not any(d.ok for d in dets):
                reasons = count_categories([d.reason for d in dets])
                raise DetectionError(f"{cfg.images}: the board was found in none of {len(dets)} "
                                     f"images ({', '.join(f'{k}: {v}' for k, v in reasons.items())})")
            camera, intr_block, cam_key = _intrinsics_stage(cfg, out_dir, log, dets, det_key)
            if cfg.camera is not None:
                inputs["camera"] = {"path": str(cfg.camera), "sha256": sha256_file(cfg.camera)}
            bp_rows, bp_key = _board_poses_stage(cfg, out_dir, log, dets, camera, [det_key, cam_key])
            cam_names = [r["image"] for r in bp_rows]
            cam_T = [r["T_cam_board"] for r in bp_rows]
            cam_ok = [bool(r["ok"]) for r in bp_rows]
            # A failed detection keeps the detector's own reason (its category counts in the
            # report); a detection whose pose failed says it was the pose.
            cam_reason = [None if r["ok"] else (
                det_by_name[r["image"]].reason if r["image"] in det_by_name and
                not det_by_name[r["image"]].ok else f"board-pose: {r['reason']}") for r in bp_rows]
            cam_rms = [r.get("rms_px") for r in bp_rows]
            cam_amb = [bool(r.get("ambiguous")) for r in bp_rows]
            cam_key_all = bp_key
            cam_has_names = True
        else:
            cam = _read_pose_spec(cfg.camera_poses, "camera")
            h = sha256_path(cfg.camera_poses["path"])
            inputs["camera_poses"] = {"path": str(cfg.camera_poses["path"]), "sha256": h,
                                      "form": plain(cam.form)}
            n = len(cam)
            cam_names = cam.names if cam.names is not None else [f"sample_{i:04d}" for i in range(n)]
            cam_has_names = cam.names is not None
            cam_T = list(cam.T)
            cam_ok, cam_reason, cam_rms, cam_amb = [True] * n, [None] * n, [None] * n, [False] * n
            cam_key_all = _key("camera_poses", h, cfg.camera_poses)
            cam_series = cam

        if cfg.image_times is not None:
            inputs["image_times"] = {"path": str(cfg.image_times), "sha256": sha256_file(cfg.image_times)}

        # ---- pair and deduplicate
        key_pairs = _key("pairs", cam_key_all, robot_key, cfg.pair_by, cfg.dedup,
                         None if cfg.image_times is None else sha256_file(cfg.image_times))
        if log.valid("pairs", key_pairs):
            pairs_doc = _read_yaml(out_dir / "samples.yaml")
            log.reused("pairs")
        else:
            t0 = time.perf_counter()
            pairs_doc = _pair_and_dedup(cfg, robot, cam_names, cam_T, cam_ok, cam_reason, cam_rms,
                                        cam_amb, det_by_name,
                                        cam_series.t_s if cfg.images is None else None,
                                        cam_has_names)
            _write_yaml(out_dir / "samples.yaml", pairs_doc)
            log.done("pairs", key_pairs, ["samples.yaml"], time.perf_counter() - t0)
        used = [s for s in pairs_doc["samples"] if s["used"]]
        if len(used) < 3:
            raise SolveError("too few usable samples to solve", {
                "used": len(used), "needed": 3, "dropped": len(pairs_doc["samples"]) - len(used),
                **(pairs_doc.get("reasons") or {})})
        T_base_tcp = np.asarray([s["T_base_tcp"] for s in used], float)
        T_cam_board = np.asarray([s["T_cam_board"] for s in used], float)
        used_names = [s["image"] for s in used]

        # ---- solve
        from pipeline.solve.motions import solve_poses

        key_solve = _key("solve", key_pairs, cfg.setup, cfg.method)
        if log.valid("solve", key_solve):
            sol = _solution_from_plain(_read_yaml(out_dir / "solution.yaml"))
            log.reused("solve")
        else:
            t0 = time.perf_counter()
            method = "new-mean" if cfg.method == "all" else cfg.method
            # The batch-family means need an anisotropic motion cloud; where it is nearly
            # isotropic (often a well-spread data set!) another closed form still determines X:
            # solve_poses falls back, and the result, the summary and the report say so.
            sol = solve_poses(T_base_tcp, T_cam_board, setup=cfg.setup, method=method, others=True,
                              fallback=FALLBACK_METHOD)
            fallback = sol.diagnostics.get("method_fallback")
            if fallback:
                say(f"{fallback['requested']} failed ({fallback['reason']}); using {fallback['used']}")
            sol_doc = {**_solution_to_plain(sol), "method_fallback": plain(fallback)}
            _write_yaml(out_dir / "solution.yaml", sol_doc)
            log.done("solve", key_solve, ["solution.yaml"], time.perf_counter() - t0)
            sol = _solution_from_plain(sol_doc)
        X = np.asarray(sol.X, float)

        # ---- uncertainty: bootstrap + leave-one-out
        key_unc = _key("uncertainty", key_solve, cfg.bootstrap_count, cfg.seed)
        if log.valid("uncertainty", key_unc):
            unc_doc = _read_yaml(out_dir / "uncertainty.yaml")
            log.reused("uncertainty")
        else:
            t0 = time.perf_counter()
            solve_fn = unc_mod.default_solver(cfg.setup, sol.method)
            # X is solve_poses' chain least squares (its closed form polished); re-solve that same
            # estimator on every resample at once, started at the full-sample answer.
            solve_many = None
            if ((sol.diagnostics or {}).get("refinement") or {}).get("applied"):
                solve_many = unc_mod.chain_solver_many(cfg.setup, X, np.asarray(sol.T_world_board, float))
            unc_doc = {}
            if cfg.bootstrap_count > 0 and len(used) >= 4:
                tick = prog.task("bootstrap", cfg.bootstrap_count)
                draws = None
                if dets is not None and cfg.camera is None:
                    draws = intrinsics_draws(camera, (intr_block or {}).get("std") or {},
                                             [det_by_name[nm] for nm in used_names], T_cam_board)
                note = ("intrinsics (fx, fy, cx, cy) drawn from their standard deviations, board "
                        "poses re-estimated (first-order update of each view's PnP minimum)"
                        if draws is not None else None)
                try:
                    u = unc_mod.bootstrap(T_base_tcp, T_cam_board, X, solve_fn,
                                          count=cfg.bootstrap_count, seed=cfg.seed, progress=tick,
                                          camera_poses=draws, camera_note=note,
                                          solve_many=solve_many)
                    unc_doc["uncertainty"] = u.as_dict()
                    unc_doc["bootstrap_rotation_deg"] = u.rotation_samples_deg.tolist()
                    unc_doc["bootstrap_translation_mm"] = u.translation_samples_mm.tolist()
                except SolveError as exc:
                    unc_doc["uncertainty"] = {"rotation_deg": None, "translation_mm": None,
                                              "method": f"bootstrap failed: {exc}"}
                tick = prog.task("leave-one-out", len(used))
                inf = unc_mod.leave_one_out(T_base_tcp, T_cam_board, X, solve_fn, names=used_names,
                                            progress=tick, solve_many=solve_many)
                unc_doc["influence"] = inf.as_list()
                unc_doc["influence_order"] = [used_names[i] for i in inf.order]
            else:
                unc_doc["uncertainty"] = {"rotation_deg": None, "translation_mm": None,
                                          "method": "not estimated (bootstrap count 0 or < 4 samples)"}
            prog.stop()
            _write_yaml(out_dir / "uncertainty.yaml", unc_doc)
            log.done("uncertainty", key_unc, ["uncertainty.yaml"], time.perf_counter() - t0)

        # ---- residuals through the whole chain, and the optional refinement
        W_mean, b_rot, b_trans = board_constancy(T_base_tcp, T_cam_board, X, cfg.setup)
        T_wb = np.asarray(sol.T_world_board, float) if getattr(sol, "T_world_board", None) is not None \
            else W_mean
        chain_px = None
        refinement = None
        obj_pts = corners = None
        if dets is not None:
            obj_pts = [np.asarray(det_by_name[n].object_points_m, float) for n in used_names]
            corners = [np.asarray(det_by_name[n].corners_px, float) for n in used_names]
            chain_px = chain_reprojection(camera, obj_pts, corners, T_base_tcp, X, T_wb, cfg.setup)
            if cfg.refine:
                key_ref = _key("refine", key_solve, cam_key)
                if log.valid("refine", key_ref):
                    refinement = _read_yaml(out_dir / "refinement.yaml")
                    log.reused("refine")
                else:
                    t0 = time.perf_counter()
                    r = refine_reprojection(camera, obj_pts, corners, T_base_tcp, X, T_wb, cfg.setup)
                    refinement = {
                        "what": "least squares over X and the board pose minimising corner "
                                "reprojection error through the whole chain (robot poses and "
                                "intrinsics fixed, soft-L1 loss at 1 px); reported beside the "
                                "closed-form answers, not chosen over them",
                        "matrix": r["X"].tolist(), "T_world_board": r["T_world_board"].tolist(),
                        "rms_before_px": r["rms_before_px"], "rms_after_px": r["rms_after_px"],
                        "rotation_deg_from_chosen": float(se3.rotation_error_deg(X, r["X"])),
                        "translation_mm_from_chosen": float(se3.translation_error_mm(X, r["X"])),
                        "evaluations": r["evaluations"], "message": r["message"]}
                    _write_yaml(out_dir / "refinement.yaml", refinement)
                    log.done("refine", key_ref, ["refinement.yaml"], time.perf_counter() - t0)

        # ---- verdict, result, report
        u_blk = dict(unc_doc["uncertainty"])
        wd = unc_mod.working_distance_m(T_cam_board)
        finite_chain = None if chain_px is None or not np.any(np.isfinite(chain_px)) else \
            float(np.sqrt(np.nanmean(chain_px ** 2)))
        distances = {m: d for m, d in (sol.distances or {}).items() if m != sol.method}
        verdict = judge(rotation_deg=u_blk.get("rotation_deg"), translation_mm=u_blk.get("translation_mm"),
                        working_distance_m=wd, samples_used=len(used), solver_distances=distances,
                        observability=sol.observability, reprojection_px=finite_chain,
                        thresholds=thresholds)
        gt = None if cfg.ground_truth is None else _ground_truth(cfg.ground_truth, X, cfg.setup)
        if gt is not None:
            inputs["ground_truth"] = {"path": str(cfg.ground_truth), "sha256": sha256_file(cfg.ground_truth)}
            gt["covered_by_uncertainty"] = bool(
                u_blk.get("rotation_deg") is not None and
                gt["rotation_deg"] <= u_blk["rotation_deg"] and
                gt["translation_mm"] <= u_blk["translation_mm"])
            if refinement is not None:
                Tg = np.asarray(gt["matrix"])
                gt["refined_rotation_deg"] = float(se3.rotation_error_deg(Tg, np.asarray(refinement["matrix"])))
                gt["refined_translation_mm"] = float(se3.translation_error_mm(Tg, np.asarray(refinement["matrix"])))

        samples_blk = {
            "used": used_names, "count_used": len(used),
            "dropped": [{"image": s["image"], "reason": s["reason"]} for s in pairs_doc["samples"]
                        if not s["used"]],
            "count_dropped": len(pairs_doc["samples"]) - len(used),
            "reasons": pairs_doc.get("reasons") or {}}
        report_data = _report_data(cfg, pairs_doc, used_names, T_base_tcp, T_cam_board, X, T_wb,
                                   b_rot, b_trans, chain_px, det_by_name, intr_block, unc_doc, sol,
                                   out_dir, wd)
        key_result = _key("result", key_solve, key_unc, cfg.refine and log.data["stages"].get(
            "refine", {}).get("key"), plain(thresholds), gt, cfg.name, sorted(inputs))
        result_path = out_dir / "handeye.yaml"
        if log.valid("result", key_result):
            log.reused("result")
            from pipeline.output.result import read_result
            result_doc = read_result(result_path)
        else:
            t0 = time.perf_counter()
            write_result(result_path, sol, uncertainty=u_blk, time_offset_s=pairs_doc.get("time_offset_s"),
                         verdict=verdict.as_dict(), samples=samples_blk,
                         pairing=pairs_doc.get("pairing"), influence=unc_doc.get("influence"),
                         refinement=refinement,
                         reprojection_px=None if chain_px is None else {
                             "what": "board corners reprojected through robot pose, X and the mean "
                                     "board pose, per used image (RMS px)",
                             "rms": finite_chain, "median": float(np.nanmedian(chain_px)),
                             "max": float(np.nanmax(chain_px))},
                         intrinsics=intr_block, board=None if board is None else board_to_dict(board),
                         inputs=inputs, ground_truth=gt, working_distance_m=wd,
                         calibration_name=cfg.name, method_fallback=getattr(sol, "method_fallback", None),
                         report_data=report_data)
            from pipeline.output.result import read_result
            result_doc = read_result(result_path)
            log.done("result", key_result, ["handeye.yaml"], time.perf_counter() - t0)
        report_path = None
        if report:
            from pipeline.output.report import write_report

            report_path = out_dir / "report.html"
            key_report = _key("report", sha256_file(result_path))
            if log.valid("report", key_report):
                log.reused("report")
            else:
                t0 = time.perf_counter()
                write_report(result_path, report_path)
                log.done("report", key_report, ["report.html"], time.perf_counter() - t0)
    return CalibrationRun(config=cfg, out_dir=out_dir, result_path=result_path, report_path=report_path,
                          result=result_doc, verdict=result_doc.get("verdict") or verdict.as_dict(),
                          stages=dict(log.events), seconds=time.perf_counter() - t_start,
                          ground_truth_error=result_doc.get("ground_truth"))


def _pair_and_dedup(cfg, robot, cam_names, cam_T, cam_ok, cam_reason, cam_rms, cam_amb,
                    det_by_name, cam_t_s=None, cam_has_names=True) -> dict:
    """Match camera samples to robot poses (pipeline.pairing), then drop duplicates
    (pipeline.dedup); every dropped sample keeps its reason."""
    from pipeline.associate import dedup
    from pipeline.associate.pairing import pair, read_image_times
    from pipeline.poses.readers import PoseSeries

    n = len(cam_names)
    # Every image takes part in pairing (a failed one with a placeholder pose) so that pairing by
    # index still lines the i-th image up with the i-th robot row; failures are dropped after.
    T_all = np.asarray([T if T is not None else np.eye(4) for T in cam_T], float)
    image_t, times_source = None, None
    if cfg.image_times is not None:
        image_t, times_source = read_image_times(cfg.image_times, names=cam_names)
    elif cam_t_s is not None:
        image_t, times_source = np.asarray(cam_t_s, float), "camera pose file times"
    camera = PoseSeries(T_all, image_t, list(cam_names) if cam_has_names else None,
                        str(cfg.images or cfg.camera_poses["path"]), {}, "camera")
    # pair_by None: product.md's rule (name, else time, else index), decided by pipeline.pairing.
    p = pair(robot, camera, pair_by=cfg.pair_by, camera_t_s=image_t, times_source=times_source)
    T_robot = np.full((n, 4, 4), np.nan)
    T_robot[p.camera_index] = p.T_base_tcp
    robot_idx = np.full(n, -1, dtype=int)
    if p.robot_index is not None:
        robot_idx[p.camera_index] = p.robot_index
    t_robot_at = np.full(n, np.nan)
    if p.t_query_s is not None:
        t_robot_at[p.camera_index] = p.t_query_s
    paired = np.zeros(n, dtype=bool)
    paired[p.camera_index] = True
    why: list = [None] * n
    for k, r in p.reasons.items():
        i = cam_names.index(k) if isinstance(k, str) and k in cam_names else int(k)
        why[i] = f"unpaired: {r}"
    for i in range(n):
        if not cam_ok[i]:
            why[i] = cam_reason[i] or "no board pose"
    keep = paired & np.asarray(cam_ok, dtype=bool)
    for i in np.flatnonzero(~keep):
        why[i] = why[i] or "unpaired"
    time_offset = p.offset_s if p.by == "time" else None
    pairing = {**plain(p.summary()), "robot_samples": len(robot), "camera_samples": n,
               "robot_form": plain(robot.form)}
    if p.by == "time":
        # Stills stamped by the host that also stamps the robot log: one clock, and the robot is
        # at rest when the frame is taken, so the offset is neither needed nor observable here.
        pairing["time_offset_method"] = ("camera and robot times taken as one clock "
                                         f"({times_source or 'camera file times'}); offset "
                                         f"{time_offset} s given, not estimated")
    # Deduplicate among the survivors only, so a failed image never shadows a good one.
    live = np.flatnonzero(keep)
    if len(live):
        names_live = [cam_names[i] for i in live]
        checks = []
        shas = [getattr(det_by_name.get(cam_names[i]), "sha256", None) for i in live]
        if det_by_name and all(s is not None for s in shas):
            checks.append(dedup.identical_images(shas, names=names_live))
        if image_t is not None:
            checks.append(dedup.repeated_timestamps(np.asarray(image_t)[live], names=names_live))
        checks.append(dedup.near_identical_poses(
            T_robot[live], min_rot_deg=float(cfg.dedup.get("min_rot_deg", 0.5)),
            min_trans_m=float(cfg.dedup.get("min_trans_m", 0.001)), names=names_live))
        if p.by == "time" and robot.t_s is not None and len(robot) > 2 * n:
            checks.append(dedup.moving_fast(
                robot.T, robot.t_s, t_robot_at[live],
                max_linear_m_s=float(cfg.dedup.get("max_linear_m_s", 0.05)),
                max_angular_deg_s=float(cfg.dedup.get("max_angular_deg_s", 5.0)), names=names_live))
        k2, r2 = dedup.combine(*checks)
        for j, i in enumerate(live):
            if not k2[j]:
                keep[i] = False
                why[i] = r2[j]
    # Are the pairs right?  Conjugation invariants of robot and camera motions, X-free: shuffled or
    # shifted pairs stop the run (SyncError, exit 3); a few bad samples are dropped with a reason.
    live = np.flatnonzero(keep)
    if len(live) >= 3:
        from pipeline.associate.pair_check import check_pairing
        from pipeline.core.errors import SyncError

        pc = check_pairing(T_robot[live], np.asarray([cam_T[i] for i in live], float), cfg.setup,
                           on_fail="return")
        pairing["pair_check"] = {"verdict": pc.verdict, "message": pc.message,
                                 "figures": plain(pc.figures)}
        if pc.verdict == "wrong":
            raise SyncError(f"the image/robot pairs do not fit together ({pc.message}); check "
                            f"pair_by and the order or names of the robot poses", )
        if pc.verdict == "suspect":
            k3, r3 = pc.keep_mask()
            for j, i in enumerate(live):
                if not k3[j]:
                    keep[i] = False
                    why[i] = r3[j]
    samples = []
    for i in range(n):
        samples.append({
            "image": cam_names[i], "used": bool(keep[i]), "reason": None if keep[i] else why[i],
            "robot_index": int(robot_idx[i]) if robot_idx[i] >= 0 else None,
            "rms_px": cam_rms[i], "ambiguous": bool(cam_amb[i]),
            "t_s": None if image_t is None else float(image_t[i]),
            "T_base_tcp": None if not np.all(np.isfinite(T_robot[i])) else T_robot[i],
            "T_cam_board": None if cam_T[i] is None else np.asarray(cam_T[i])})
    reasons_count = count_categories([s["reason"] for s in samples])
    trace = None
    if p.by == "time" and robot.t_s is not None and len(robot) > 10:
        # The robot's speed over the log, thinned for the report's time-alignment plot.
        t_grid = np.linspace(robot.t_s[0], robot.t_s[-1], min(1500, len(robot)))
        lin, ang, ok = dedup.robot_speed(robot.T, robot.t_s, t_grid)
        trace = {"t_s": t_grid[ok], "linear_m_s": lin[ok], "angular_deg_s": np.degrees(ang[ok]),
                 "image_t_robot_s": t_robot_at, "images": list(cam_names)}
    return plain({"frames": "T_base_tcp: TCP into robot base; T_cam_board: board into camera; metres",
                  "pairing": pairing, "time_offset_s": time_offset, "samples": samples,
                  "reasons": reasons_count, "speed_trace": trace})


def _report_data(cfg, pairs_doc, used_names, T_base_tcp, T_cam_board, X, T_wb, b_rot, b_trans,
                 chain_px, det_by_name, intr_block, unc_doc, sol, out_dir, wd) -> dict:
    """What `handeye report` needs beyond the result's own blocks, from this run alone."""
    per = {n: i for i, n in enumerate(used_names)}
    images = []
    for s in pairs_doc["samples"]:
        d = det_by_name.get(s["image"])
        i = per.get(s["image"])
        row = {"image": s["image"], "used": s["used"], "reason": s["reason"], "rms_px": s.get("rms_px"),
               "chain_rms_px": None if chain_px is None or i is None else chain_px[i],
               "board_rot_deg": None if i is None else float(b_rot[i]),
               "board_trans_mm": None if i is None else float(b_trans[i]),
               "T_base_tcp": s.get("T_base_tcp"), "T_cam_board": s.get("T_cam_board"),
               "t_s": s.get("t_s")}
        if d is not None:
            row["detected"] = bool(d.ok)
            row["detection_reason"] = d.reason
            row["image_size"] = None if d.image_size is None else list(d.image_size)
            if d.ok and d.corners_px is not None:
                row["corners_px"] = np.round(np.asarray(d.corners_px, float), 2)
        images.append(row)
    images_dir = None
    if cfg.images is not None:
        images_dir = {"absolute": str(cfg.images),
                      "relative_to_result": os.path.relpath(cfg.images, out_dir)}
    thumbs = None
    if cfg.images is not None and (out_dir / THUMBNAILS).is_file():
        thumbs = {"absolute": str(out_dir / THUMBNAILS), "relative_to_result": THUMBNAILS}
    return plain({
        "images_dir": images_dir,
        "thumbnails": thumbs,
        "images": images,
        "working_distance_m": wd,
        "residual_rot_deg": getattr(sol, "residual_rot_deg", None),
        "residual_trans_mm": getattr(sol, "residual_trans_mm", None),
        "bootstrap_rotation_deg": unc_doc.get("bootstrap_rotation_deg"),
        "bootstrap_translation_mm": unc_doc.get("bootstrap_translation_mm"),
        "T_world_board": T_wb,
        "pairing": pairs_doc.get("pairing"),
        "speed_trace": pairs_doc.get("speed_trace"),
    })


# ------------------------------------------------------------------------------------ batch

@dataclass
class BatchRow:
    name: str
    config: str
    status: str            # good | usable | unreliable | failed
    rotation_deg: float | None = None
    translation_mm: float | None = None
    samples_used: int | None = None
    result: str | None = None
    error: str | None = None
    exit_code: int = 0
    gt_rotation_deg: float | None = None
    gt_translation_mm: float | None = None


def run_batch(configs: list[Path], out_dir: Path, progress: bool = False, echo=None) -> list[BatchRow]:
    """Every config into its own subfolder of `out_dir`; one row each, failures included."""
    rows = []
    seen: dict[str, int] = {}
    for cpath in configs:
        try:
            cfg = load_config(cpath)
            name = cfg.name
        except HandEyeError as exc:
            rows.append(BatchRow(name=cpath.stem, config=str(cpath), status="failed", error=str(exc),
                                 exit_code=exc.exit_code))
            continue
        seen[name] = seen.get(name, 0) + 1
        sub = name if seen[name] == 1 else f"{name}-{seen[name]}"
        try:
            run = run_calibration(cfg, out_dir / sub, progress=progress, echo=echo)
            u = run.result.get("uncertainty") or {}
            gt = run.ground_truth_error or {}
            rows.append(BatchRow(name=name, config=str(cpath), status=run.verdict["level"],
                                 rotation_deg=u.get("rotation_deg"), translation_mm=u.get("translation_mm"),
                                 samples_used=(run.result.get("samples") or {}).get("count_used"),
                                 result=str(run.result_path),
                                 gt_rotation_deg=gt.get("rotation_deg"),
                                 gt_translation_mm=gt.get("translation_mm")))
        except HandEyeError as exc:
            rows.append(BatchRow(name=name, config=str(cpath), status="failed", error=str(exc),
                                 exit_code=exc.exit_code))
    write_batch_summary(rows, out_dir)
    return rows


def write_batch_summary(rows: list[BatchRow], out_dir: Path):
    from dataclasses import asdict

    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {"calibrations": [asdict(r) for r in rows],
           "passed": all(r.status in ("good", "usable") for r in rows)}
    write_text_atomic(out_dir / "summary.json", json.dumps(plain(doc), indent=1))
    fields = list(asdict(rows[0]).keys()) if rows else ["name"]
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    for r in rows:
        w.writerow(asdict(r))
    write_text_atomic(out_dir / "summary.csv", buf.getvalue())


def summary_text(run: CalibrationRun) -> str:
    """The short plain summary printed at the end of a run."""
    r = run.result
    tr = r["transform"]
    u = r.get("uncertainty") or {}
    v = run.verdict or {}
    polished = ", polished on the pose chains" if r.get("method_detail") else ""
    lines = [f"{r['name']} ({r['setup']}, {r.get('method')}{polished}):",
             "  translation_m " + ", ".join(f"{x:+.5f}" for x in tr["translation_m"]),
             "  quat_xyzw     " + ", ".join(f"{x:+.6f}" for x in tr["quat_xyzw"]),
             f"  ur_pose       {tr['ur_pose']}"]
    if u.get("rotation_deg") is not None:
        lines.append(f"  uncertainty   {u['rotation_deg']:.3g} deg, {u['translation_mm']:.3g} mm "
                     f"({100 * float(u.get('level', 0.95)):.0f}%, bootstrap x{u.get('count')})")
    else:
        lines.append(f"  uncertainty   not estimated: {u.get('method')}")
    s = r.get("samples") or {}
    lines.append(f"  samples       {s.get('count_used')} used, {s.get('count_dropped')} dropped"
                 + (f" ({', '.join(f'{k} {n}' for k, n in (s.get('reasons') or {}).items())})"
                    if s.get("reasons") else ""))
    fb = r.get("method_fallback")
    if fb:
        why = fb["reason"] if len(fb["reason"]) <= 140 else fb["reason"][:140].rsplit(" ", 1)[0] + " ..."
        lines.append(f"  note          {fb['requested']} could not solve ({why}); answer from "
                     f"{fb['used']}")
    gt = run.ground_truth_error
    if gt:
        what = "vs reference" if gt.get("kind") == "published reference" else "vs truth    "
        lines.append(f"  {what}  {gt['rotation_deg']:.3g} deg, {gt['translation_mm']:.3g} mm")
    lines.append(f"  verdict       {str(v.get('level', '?')).upper()}")
    for reason in v.get("reasons") or []:
        lines.append(f"                - {reason}")
    reused = [k for k, e in run.stages.items() if e == "reused"]
    lines.append(f"  result        {run.result_path}")
    if run.report_path is not None:
        lines.append(f"  report        {run.report_path}")
    lines.append(f"  time          {run.seconds:.1f} s" + (f" (reused: {', '.join(reused)})" if reused else ""))
    return "\n".join(lines)
