"""The first stages of a run: the robot poses, and the camera side (images, or a camera pose file;
or a ROS bag's image topic or camera pose topic, pipeline.bags.source).

Frames and units (docs/conventions.md): robot poses `T_base_tcp`, board poses `T_cam_board`, both
as the files say until the conventions stage decides how to read them (camera poses from images
are PnP's `T_cam_board` and need no decision); metres, seconds, pixels in `_px` figures.

With images the camera side is three cached stages: detect -> intrinsics (unless a camera file is
given) -> board poses.  Every image stays a sample, the failed ones with their Reason, so that
pairing by index still lines the i-th image up with the i-th robot row.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.associate import pairing
from pipeline.bags import source as bags
from pipeline.core.errors import DetectionError, InputError
from pipeline.core.fileio import plain, read_yaml, sha256_file, sha256_path, write_yaml
from pipeline.core.keys import stage_key
from pipeline.core.reasons import Reason, count_reasons, describe_counts
from pipeline.core.samples import Sample, Samples
from pipeline.images.camera import CameraModel, read_camera, write_camera
from pipeline.images.imagefile import KnownHash, known_hashes, list_images
from pipeline.output.result import intrinsics_block
from pipeline.poses.readers import read_poses
from pipeline.poses.records import CameraPoses, PoseForm, RobotPoses
from pipeline.run.cache import Product, Progress, StageRunner, yaml_product
from pipeline.run.config import CalibrationConfig, IntrinsicsOptions

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
THUMBNAILS = "thumbnails.json"   # in the work folder, beside the result: the report's thumbnails

# How a camera series built from board poses reads to the convention check: fixed by the format.
_PNP_FORM = PoseForm.fixed("board poses (PnP)", "camera", names=True)


@dataclass(frozen=True)
class RobotSide:
    series: RobotPoses
    key: str
    inputs: dict


@dataclass(frozen=True)
class CameraSide:
    """The camera samples before pairing (`samples`, T_base_tcp not yet set; failed views carry
    their Reason), as CameraPoses for pairing and the convention check (`series`:
    every sample, an identity placeholder where no board pose exists), and what produced them."""

    samples: Samples
    series: CameraPoses
    key: str
    inputs: dict
    times_source: str | None = None
    has_names: bool = True
    detections: dict | None = None      # image name -> Detection
    camera: object = None               # CameraModel used for the board poses
    intrinsics: dict | None = None      # the result's intrinsics block
    board: object = None                # BoardSpec
    notes: list = field(default_factory=list)
    candidates: dict | None = None      # image name -> the poses its view admits (BoardPose)

    @property
    def from_images(self) -> bool:
        return self.detections is not None


def read_robot(cfg: CalibrationConfig) -> RobotSide:
    if cfg.bag is not None:
        return robot_from_bag(cfg)
    spec = cfg.robot_poses
    series = read_poses(spec.path, "robot", **spec.read_options())
    h = sha256_path(spec.path)
    return RobotSide(series, stage_key("robot", h, spec.read_options()),
                     {"robot_poses": {"path": str(spec.path), "sha256": h, "form": series.form.as_dict()}})


def robot_from_bag(cfg: CalibrationConfig) -> RobotSide:
    """A bag's robot poses: the tf chain or the pose topic (pipeline.bags.source)."""
    s = bags.scan(cfg)
    return RobotSide(bags.robot_series(s), stage_key("robot-bag", s.key),
                     {"bag": {"path": str(s.path), "sha256": s.sha256, "robot": s.robot_what,
                              "image_topic": s.image_topic, "camera_info_topic": s.info_topic,
                              "camera_pose_topic": s.camera_pose_topic,
                              "notes": list(s.notes) + s.camera_notes}})


# ------------------------------------------------------------------------------ camera times

def camera_times(cfg: CalibrationConfig, names: list[str] | None, own_t_s) -> tuple:
    """(times on the camera clock or None, where they came from): the image-times sidecar CSV (or
    a folder of images timed by EXIF), a pattern over the sample names, or the pose file's own."""
    if cfg.image_times is None and cfg.image_time_pattern is None:
        return (None, None) if own_t_s is None else (np.asarray(own_t_s, float), "camera file times")
    if names is None:
        raise InputError("image times need named camera samples (an 'image' column)",
                         field="image_times" if cfg.image_times else "image_time_pattern")
    if cfg.image_times is not None and cfg.image_times.is_dir():
        files = {f.stem.lower(): f for f in cfg.image_times.iterdir() if f.is_file()}
        missing = [nm for nm in names if Path(nm).stem.lower() not in files]
        if missing:
            raise InputError(f"expected an image for camera sample '{missing[0]}'",
                             path=str(cfg.image_times))
        return pairing.image_times_from_exif([files[Path(nm).stem.lower()] for nm in names])
    if cfg.image_times is not None:
        return pairing.read_image_times(cfg.image_times, names)
    pattern = None if cfg.image_time_pattern == "last-number" else cfg.image_time_pattern
    return pairing.image_times_from_names(names, pattern)


def _with_times(samples: list[Sample], t_s) -> list[Sample]:
    if t_s is None:
        return samples
    return [replace(s, t_s=float(t)) for s, t in zip(samples, t_s)]


def _series(samples: list[Sample], t_s, names, source: str, form: PoseForm) -> CameraPoses:
    T_cam_board = np.asarray([np.eye(4) if s.T_cam_board is None else s.T_cam_board
                              for s in samples], float)
    return CameraPoses(T_cam_board=T_cam_board, t_s=None if t_s is None else np.asarray(t_s, float),
                       names=names, source=source, form=form)


# ------------------------------------------------------------------------- camera pose file

def camera_from_pose_file(cfg: CalibrationConfig) -> CameraSide:
    spec = cfg.camera_poses
    cam = read_poses(spec.path, "camera", **spec.read_options())
    if spec.path == cfg.robot_poses.path and spec.path.is_file() and \
            not cam.form.format.endswith("-pairs"):
        raise InputError("expected a camera pose file (camera_poses, --camera-poses): the robot "
                         "file holds no [robot, camera] pairs", path=str(spec.path),
                         field="camera_poses")
    h = sha256_path(spec.path)
    key = stage_key("camera_poses", h, spec.read_options(), cfg.image_time_pattern,
                    None if cfg.image_times is None else sha256_path(cfg.image_times))
    inputs = {"camera_poses": {"path": str(spec.path), "sha256": h, "form": cam.form.as_dict()}}
    if cfg.image_times is not None:
        inputs["image_times"] = {"path": str(cfg.image_times), "sha256": sha256_path(cfg.image_times)}
    return camera_from_series(cfg, cam, key, inputs)


def camera_from_series(cfg: CalibrationConfig, cam: CameraPoses, key: str, inputs: dict,
                       times_source: str | None = None) -> CameraSide:
    """The camera side of read camera poses (a pose file, or a bag's camera pose topic): one
    Sample per pose, timed by the image times the config names, else the series' own
    (`times_source` then says where those came from)."""
    names = cam.names if cam.names is not None else [f"sample_{i:04d}" for i in range(len(cam))]
    t_s, src = camera_times(cfg, cam.names, cam.t_s)
    times = [None] * len(names) if t_s is None else [float(t) for t in t_s]
    samples = [Sample(n, T_cam_board=T, t_s=t) for n, T, t in zip(names, cam.T_cam_board, times)]
    series = replace(cam, t_s=t_s)
    if times_source is not None and src == "camera file times":
        src = times_source
    return CameraSide(Samples(samples), series, key, inputs, times_source=src,
                      has_names=cam.names is not None)


# ------------------------------------------------------------------------------------ images

def image_files(folder: Path) -> list[Path]:
    """Every entry of the folder named like an image (pipeline.images.imagefile.list_images: also
    those that are no regular file, which detection lists with their Reason)."""
    if not folder.is_dir():
        raise InputError("expected a folder of images", path=str(folder))
    files = list_images(folder)[0]
    if not files:
        raise DetectionError(f"{folder}: no images ({', '.join(IMAGE_EXTS)}) in the folder")
    return files


def _detect(cfg: CalibrationConfig, runner: StageRunner, board, progress: bool):
    from pipeline.images.board import board_key
    from pipeline.images.detect_cache import CACHE_VERSION
    from pipeline.images.detect_folder import detect_folder
    from pipeline.images.detection import DetectorSettings
    from pipeline.images.detections_file import SCHEMA, read_detections, write_detections, write_thumbnails

    files = image_files(cfg.images)
    # Hashed once: the stage key's hashes are the ones detection records (imagefile.known_hash).
    known = known_hashes(files)
    # An entry that is no readable file has its Reason instead, so the key still changes with it.
    hashes = {n: k.sha256 if isinstance(k, KnownHash) else str(k) for n, k in known.items()}
    settings = DetectorSettings().to_dict()

    def compute():
        cache = None if runner.work_dir is None else runner.work_dir / "cache"
        with Progress(progress) as bars:
            return list(detect_folder(cfg.images, board, cache_dir=cache if cache else False,
                                      on_image=bars.task("detecting", len(files)),
                                      known={n: k for n, k in known.items()
                                             if isinstance(k, KnownHash)}))

    def save(dets, folder):
        # Stage products: not fsynced (pipeline.run.cache; only the result and the report are).
        write_detections(folder / "detections.json", dets, board, fsync=False)
        # The report's thumbnails, made by the detector from the pixels it decoded.
        write_thumbnails(folder / THUMBNAILS, dets)
        return ["detections.json", THUMBNAILS]

    dets = runner.run("detect", (board_key(board), hashes, __version__, settings, SCHEMA,
                                 CACHE_VERSION), compute,
                      Product(save, lambda folder: list(read_detections(folder / "detections.json"))))
    return dets, hashes, _check_board(cfg, dets, board)


def _check_board(cfg: CalibrationConfig, dets, board):
    """The board file against the photos (pipeline.images.board_check): InputError naming the
    line to change when they show another board; else what agreed, for the result's inputs. Run
    on every run, the detect stage cached or not: it reads the decoded markers, not the photos."""
    from pipeline.images.board_check import check_board

    return check_board(dets, board, images_dir=cfg.images, source=_board_source(cfg))


def _board_source(cfg: CalibrationConfig) -> str:
    """The board file, or the configuration holding the board mapping, for the check's message."""
    if not isinstance(cfg.board, dict):
        return str(cfg.board)
    return f"{cfg.source} (board)" if cfg.source is not None else "the board mapping"


def _intrinsics(cfg: CalibrationConfig, options: IntrinsicsOptions, runner: StageRunner, dets):
    from pipeline.images.intrinsics import calibrate_intrinsics

    if cfg.camera is not None:
        cam = read_camera(cfg.camera)
        return cam, {**intrinsics_block(cam), "source": str(cfg.camera)}

    def compute():
        res = calibrate_intrinsics(dets, model=options.intrinsics_model)
        return res.camera, {**intrinsics_block(res), "source": "estimated from the detections"}

    def save(product, folder):
        write_yaml(folder / "intrinsics.yaml", product[1])
        write_camera(folder / "camera.yaml", product[0], fsync=False)
        return ["intrinsics.yaml", "camera.yaml"]

    def load(folder):
        b = read_yaml(folder / "intrinsics.yaml")
        return CameraModel(np.asarray(b["K"], float), np.asarray(b["dist"], float), b.get("width"),
                           b.get("height"), b.get("model") or "radtan5", b.get("rms_px")), b

    return runner.run("intrinsics", (runner.keys["detect"], options), compute,
                      Product(save, load))


def _board_poses(runner: StageRunner, dets, camera, camera_key, board=None):
    from pipeline.images.board_pose import estimate_board_poses

    def to_doc(poses):
        return {"frames": "T_cam_board: board frame into camera optical frame, metres",
                "poses": [board_pose_as_dict(p) for p in poses]}

    return runner.run("board_poses", (runner.keys["detect"], camera_key, BOARD_POSE_FIELDS),
                      lambda: estimate_board_poses(dets, camera, board=board),
                      yaml_product("board_poses.yaml", to_doc,
                                   lambda doc: [board_pose_from_dict(d) for d in doc["poses"]]))


# What board_poses.yaml keeps of each BoardPose (and its Reason): in the stage key, so that a
# product of another layout is recomputed.
BOARD_POSE_FIELDS = ("image", "T_cam_board", "rms_px", "ambiguous", "ok", "rms_alt_px", "n_points",
                     "T_cam_board_alt", "candidates")


def board_pose_as_dict(p) -> dict:
    d = {f: plain(getattr(p, f)) for f in BOARD_POSE_FIELDS}
    d["reason"] = None if p.reason is None else Reason.from_dict(p.reason).as_dict() \
        if isinstance(p.reason, (Reason, dict)) else str(p.reason)
    return d


def board_pose_from_dict(d: dict):
    from pipeline.images.board_pose import BoardPose

    r = d.get("reason")
    return BoardPose(image=d["image"], T_cam_board=d.get("T_cam_board"), rms_px=d.get("rms_px"),
                     ambiguous=bool(d.get("ambiguous")), ok=bool(d["ok"]),
                     reason=Reason.from_dict(r) if isinstance(r, dict) else r,
                     rms_alt_px=d.get("rms_alt_px"), n_points=int(d.get("n_points") or 0),
                     T_cam_board_alt=d.get("T_cam_board_alt"),
                     candidates=tuple(d.get("candidates") or ()))


def camera_from_images(cfg: CalibrationConfig, options: IntrinsicsOptions, runner: StageRunner,
                       progress: bool) -> CameraSide:
    """Detect -> intrinsics -> board poses, each a cached stage; one Sample per image."""
    from pipeline.images.board import board_to_dict, load_board

    board = load_board(cfg.board, base_dir=cfg.base_dir) if isinstance(cfg.board, dict) \
        else load_board(cfg.board)
    inputs = {} if isinstance(cfg.board, dict) else {
        "board": {"path": str(cfg.board), "sha256": sha256_file(cfg.board)}}
    dets, hashes, check = _detect(cfg, runner, board, progress)
    inputs["images"] = {"path": str(cfg.images), "count": len(hashes), "sha256": hashes}
    if check is not None:
        inputs["board_check"] = check.as_dict()
    if not any(d.ok for d in dets):
        raise DetectionError(f"{cfg.images}: the board was found in none of {len(dets)} images "
                             f"({describe_counts(count_reasons(d.reason for d in dets))})")
    camera, intr = _intrinsics(cfg, options, runner, dets)
    cam_key = stage_key("camera", sha256_file(cfg.camera)) if cfg.camera else runner.keys["intrinsics"]
    if cfg.camera is not None:
        inputs["camera"] = {"path": str(cfg.camera), "sha256": sha256_file(cfg.camera)}
    poses = _board_poses(runner, dets, camera, cam_key, board)
    by_name = {d.image: d for d in dets}
    samples = _view_samples(poses, by_name)
    names = [s.name for s in samples]
    t_s, src = camera_times(cfg, names, None)
    samples = _with_times(samples, t_s)
    if cfg.image_times is not None and cfg.image_times.is_file():
        inputs["image_times"] = {"path": str(cfg.image_times), "sha256": sha256_file(cfg.image_times)}
    key = stage_key("camera", runner.keys["board_poses"], cfg.image_time_pattern,
                    inputs.get("image_times", {}).get("sha256"))
    return CameraSide(Samples(samples), _series(samples, t_s, names, str(cfg.images), _PNP_FORM),
                      key, inputs, times_source=src, has_names=True, detections=by_name,
                      camera=camera, intrinsics=intr, board=board_to_dict(board),
                      candidates={p.image: p.candidates for p in poses if p.ok and p.candidates})


def _view_samples(poses, by_name: dict) -> list[Sample]:
    samples = []
    for p in poses:
        d = by_name.get(p.image)
        # A failed detection keeps the detector's own reason; a good one whose pose failed, the pose's.
        reason = None if p.ok else (d.reason if d is not None and not d.ok else p.reason)
        samples.append(Sample(p.image, T_cam_board=p.T_cam_board if p.ok else None, rms_px=p.rms_px,
                              ambiguous=p.ambiguous, sha256=getattr(d, "sha256", None) or None,
                              reason=reason))
    return samples


# -------------------------------------------------------------------------------------- bags

def _detect_bag(runner: StageRunner, scan, board, progress: bool):
    """The detect stage over a bag's image topic: [(Detection, header stamp s)], frames decoded
    and detected as they stream (pipeline.bags.source.detect_frames); kept like a folder's."""
    from pipeline.images.board import board_key
    from pipeline.images.detect_cache import CACHE_VERSION
    from pipeline.images.detection import DetectorSettings
    from pipeline.images.detections_file import SCHEMA, read_detections, write_detections, write_thumbnails

    def save(items, folder):
        write_detections(folder / "detections.json", [d for d, _ in items], board, fsync=False)
        write_thumbnails(folder / THUMBNAILS, [d for d, _ in items])
        write_yaml(folder / "frame_times.yaml", {"t_s": [float(t) for _, t in items]})
        return ["detections.json", THUMBNAILS, "frame_times.yaml"]

    def load(folder):
        dets = list(read_detections(folder / "detections.json"))
        return list(zip(dets, read_yaml(folder / "frame_times.yaml")["t_s"]))

    return runner.run("detect", (board_key(board), scan.sha256, scan.image_topic, __version__,
                                 DetectorSettings().to_dict(), SCHEMA, CACHE_VERSION),
                      lambda: _detect_frames(scan, board, progress), Product(save, load))


def _detect_frames(scan, board, progress: bool):
    with Progress(progress) as prog:
        return bags.detect_frames(scan, board, prog.task("reading bag", scan.image_count))


def camera_from_bag(cfg: CalibrationConfig, options: IntrinsicsOptions, runner: StageRunner,
                    progress: bool) -> CameraSide:
    """A bag's image topic as the camera side: detect (streamed) -> intrinsics (the topic's
    camera_info, a camera file, or estimated) -> board poses; one Sample per frame, timed by its
    header stamp.  A camera pose topic instead: its poses, as a camera pose file's
    (camera_from_series)."""
    from pipeline.images.board import board_to_dict, load_board

    scan = bags.scan(cfg)
    if scan.camera_pose_topic is not None:       # T_cam_board from a pose topic: no images
        return camera_from_series(cfg, bags.camera_series(scan), stage_key("camera-bag", scan.key), {},
                                  times_source=f"header stamps of {scan.camera_pose_topic}")
    if cfg.board is None:
        raise InputError(f"expected a board (--board BOARD.yaml) to detect in the frames on "
                         f"{scan.image_topic}", path=str(scan.path), field="board")
    board = load_board(cfg.board, base_dir=cfg.base_dir) if isinstance(cfg.board, dict) \
        else load_board(cfg.board)
    inputs = {} if isinstance(cfg.board, dict) else {
        "board": {"path": str(cfg.board), "sha256": sha256_file(cfg.board)}}
    items = _detect_bag(runner, scan, board, progress)
    dets = [d for d, _ in items]
    from pipeline.images.board_check import check_board

    check = check_board(dets, board, source=_board_source(cfg))   # the frames' decoded markers only
    if check is not None:
        inputs["board_check"] = check.as_dict()
    if not any(d.ok for d in dets):
        raise DetectionError(f"{scan.path}: the board was found in none of {len(dets)} frames on "
                             f"{scan.image_topic} ({describe_counts(count_reasons(d.reason for d in dets))})")
    if cfg.camera is None and cfg.use_camera_info:
        camera = scan.camera
        intr = {**intrinsics_block(camera), "source": f"camera_info on {scan.info_topic} ({scan.path})"}
        cam_key = stage_key("camera_info", intr)
    else:
        camera, intr = _intrinsics(cfg, options, runner, dets)
        cam_key = stage_key("camera", sha256_file(cfg.camera)) if cfg.camera else runner.keys["intrinsics"]
        if cfg.camera is not None:
            inputs["camera"] = {"path": str(cfg.camera), "sha256": sha256_file(cfg.camera)}
    poses = _board_poses(runner, dets, camera, cam_key)
    samples = _with_times(_view_samples(poses, {d.image: d for d in dets}), [t for _, t in items])
    names = [s.name for s in samples]
    t_s = np.asarray([t for _, t in items], float)
    return CameraSide(Samples(samples), _series(samples, t_s, names, str(scan.path), _PNP_FORM),
                      stage_key("camera", runner.keys["board_poses"]), inputs,
                      times_source=f"header stamps of {scan.image_topic}", has_names=True,
                      detections={d.image: d for d in dets}, camera=camera, intrinsics=intr,
                      board=board_to_dict(board), notes=list(scan.notes))


def read_camera_side(cfg: CalibrationConfig, options: IntrinsicsOptions, runner: StageRunner,
                     progress: bool) -> CameraSide:
    if cfg.bag is not None:
        return camera_from_bag(cfg, options, runner, progress)
    return camera_from_images(cfg, options, runner, progress) if cfg.images is not None else \
        camera_from_pose_file(cfg)
