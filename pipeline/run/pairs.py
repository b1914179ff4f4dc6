"""The association stages: pair camera samples with robot poses, decide the conventions and the setup,
align the clocks, and filter -- one code path for every command.

Frames and units (docs/conventions.md): after this stage every used sample holds `T_base_tcp` (TCP
in the robot base) and `T_cam_board` (board in the camera), metres, read the way the data are
consistent; `t_robot = t_cam + offset_s`, seconds.

Order, and why:
1. pair by index, name or time.  By time the clock offset is taken as given, or as irrelevant
   where the robot is at rest at every camera time (stills), or else estimated X-free first
   (angular speeds and motion angles do not depend on the setup or on the files' directions);
2. the conventions: which reading of the files (robot direction, units, rotation form, and the
   setup when not stated) makes the pairs consistent (pipeline.poses.conventions);
3. with an estimated offset, the offset refined jointly with X under that reading, and the
   samples paired again at it;
4. the filters: duplicates, motion blur, and the pair-integrity check, each dropping samples
   with a Reason; a pairing that is evidently wrong stops the run (exit 3).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.core.errors import InputError, SolveError, SyncError
from pipeline.core.fileio import plain
from pipeline.core.reasons import Reason
from pipeline.core.samples import Samples
from pipeline.core.setup import Setup
from pipeline.poses.readers import PoseSeries, read_poses
from pipeline.run.config import CalibrationConfig
from pipeline.run.inputs import CameraSide, RobotSide

MIN_SAMPLES = 3


@dataclass(frozen=True)
class Association:
    """What the association stages decided: the samples (all of them; the used ones paired and
    in canonical frames), the setup, and the evidence for each decision."""

    samples: Samples
    setup: Setup
    pairing: dict
    time_offset: dict | None = None
    conventions: dict | None = None
    pair_check: dict | None = None
    speed_trace: dict | None = None
    notes: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    @property
    def time_offset_s(self) -> float | None:
        return None if self.time_offset is None else self.time_offset["offset_s"]

    def as_doc(self) -> dict:
        return plain({**self.samples.as_doc(), "setup": self.setup.value, "pairing": self.pairing,
                      "time_offset": self.time_offset, "conventions": self.conventions,
                      "pair_check": self.pair_check, "speed_trace": self.speed_trace,
                      "notes": self.notes, "warnings": self.warnings})

    @classmethod
    def from_doc(cls, doc: dict) -> "Association":
        return cls(Samples.from_doc(doc), Setup(doc["setup"]), doc["pairing"], doc.get("time_offset"),
                   doc.get("conventions"), doc.get("pair_check"), doc.get("speed_trace"),
                   list(doc.get("notes") or []), list(doc.get("warnings") or []))


def too_few(samples: Samples, where: str) -> SolveError:
    counts = samples.reason_counts()
    return SolveError(f"too few usable samples to solve {where}", {
        "used": len(samples.used), "needed": MIN_SAMPLES, "dropped": len(samples.dropped), **counts})


# ------------------------------------------------------------------------------------ 1. pair

def _usable(camera: CameraSide) -> np.ndarray:
    return np.asarray([s.used for s in camera.samples], dtype=bool)


def _pair(robot: PoseSeries, camera: CameraSide, by: str, offset_s: float, cfg: CalibrationConfig,
          series: PoseSeries | None = None):
    """pipeline.associate.pairing.pair over every camera sample (failed views keep their place, so
    that pairing by index lines up), restricted afterwards to the usable ones."""
    from pipeline.associate.pairing import pair

    p = pair(robot, series or camera.series, pair_by=by, camera_t_s=camera.series.t_s,
             times_source=camera.times_source, offset_s=offset_s, max_gap_s=cfg.max_gap_s)
    return p.subset(_usable(camera)[p.camera_index])


def choose_pair_by(cfg: CalibrationConfig, robot: PoseSeries, camera: CameraSide) -> tuple[str, str]:
    """The rule and why: stated, else by name where both sides name samples, else by time where
    both carry times, else by index."""
    from pipeline.associate.pairing import default_pair_by

    if cfg.pair_by is not None:
        return cfg.pair_by, "stated"
    names = camera.series if camera.has_names else replace(camera.series, names=None)
    return default_pair_by(robot, names, camera.series.t_s)


def _camera_stream(camera: CameraSide, series: PoseSeries | None = None):
    """(T_cam_board, t_s) of the usable camera samples with finite times, in time order (the
    estimators want a stream; names need not sort by time)."""
    series = series or camera.series
    t = series.t_s
    m = _usable(camera) & np.isfinite(t)
    order = np.argsort(t[m], kind="stable")
    return series.T[m][order], t[m][order]


# Where the robot rests at most camera times the set is stills (the robot stops for each frame)
# and the offset is not observable; nor is it without a robot stream denser than the camera's.
STILL_FRACTION = 0.5
MIN_STREAM_FRAMES = 10


def first_offset(cfg: CalibrationConfig, robot: PoseSeries, camera: CameraSide) -> dict:
    """The offset to pair at before the setup is known: given; 0 for stills (the robot at rest at
    most camera times: the offset changes no pair of a frame at rest and cannot be observed,
    and frames taken while it moved are dropped as moving-fast); else the X-free coarse
    estimate, refined once the conventions are decided."""
    from pipeline.associate.timesync import coarse_offset, robot_at_rest

    if cfg.offset_s is not None:
        return {"offset_s": float(cfg.offset_s), "estimated": False, "method": "given"}
    if robot.t_s is None or camera.series.t_s is None:
        raise InputError("pairing by time needs times on both sides (a timestamp column, an "
                         "image-times file or a name pattern)", field="pair_by")
    cam_T, cam_t = _camera_stream(camera)
    if len(robot) <= 2 * len(cam_t) or len(cam_t) < MIN_STREAM_FRAMES:
        return {"offset_s": 0.0, "estimated": False,
                "method": f"not estimated: {len(robot)} robot samples beside {len(cam_t)} camera "
                          f"samples are not two continuous streams (needed: at least "
                          f"{MIN_STREAM_FRAMES} camera samples and a robot log over twice as "
                          "dense), so the offset cannot be observed; taken as 0"}
    inside = (cam_t >= robot.t_s[0]) & (cam_t <= robot.t_s[-1])
    rest = robot_at_rest(robot.T, robot.t_s, cam_t[inside]) if inside.any() else np.zeros(0, bool)
    if rest.size and rest.mean() >= STILL_FRACTION:
        return {"offset_s": 0.0, "estimated": False,
                "method": f"not estimated: stills (the robot is at rest at {int(rest.sum())} of "
                          f"{rest.size} camera times, where the offset changes no pair and cannot "
                          "be observed); taken as 0"}
    c = coarse_offset(robot.T, robot.t_s, cam_T, cam_t)
    return {"offset_s": float(c["offset_s"]), "estimated": True, "method": "coarse (X-free)",
            "coarse": plain(c)}


# ------------------------------------------------------------------------------ 2. conventions

def _explicit(cfg: CalibrationConfig) -> dict:
    r = cfg.robot_poses
    c = cfg.camera_poses
    return {"units": r.units, "rotation": r.rotation, "inverted": r.inverted,
            "camera_units": None if c is None else c.units,
            "camera_rotation": None if c is None else c.rotation,
            "camera_inverted": None if c is None else c.inverted,
            "setup": None if cfg.setup is None else cfg.setup.value}


def decide_conventions(cfg: CalibrationConfig, robot: PoseSeries, camera: CameraSide, p_used):
    """ConventionReport of pipeline.poses.conventions.check_series on the usable pairs, or None
    when the check is off.  Where no reading fits, broken pairs are the likelier cause: the pair
    check's invariants ignore direction and setup, so they are asked first (exit 3 with figures)."""
    from pipeline.associate.pair_check import check_pairing
    from pipeline.poses.conventions import check_series

    if not cfg.check_conventions:
        return None
    try:
        return check_series(robot, camera.series, p_used, setup=cfg.setup, explicit=_explicit(cfg),
                            camera_scale_free=cfg.camera_scale == "free")
    except InputError:
        pc = check_pairing(p_used.T_base_tcp, p_used.T_cam_board, on_fail="return")
        if pc.verdict == "wrong":
            raise wrong_pairs(pc) from None
        raise


def _reread(series: PoseSeries, kind: str, units, rotation, inverted, time_column) -> PoseSeries:
    f = series.form
    if (f.get("units"), f.get("rotation"), bool(f.get("inverted"))) == (units, rotation, bool(inverted)):
        return series
    return read_poses(series.source, kind, units=units, rotation=rotation, inverted=inverted,
                      time_column=time_column)


def canonical_series(cfg, robot: PoseSeries, camera: CameraSide, rep) -> tuple[PoseSeries, PoseSeries]:
    """The robot and camera series re-read the way the convention check found consistent."""
    if rep is None:
        return robot, camera.series
    robot2 = _reread(robot, "robot", rep.robot_units, rep.robot_rotation, rep.robot_inverted,
                     cfg.robot_poses.time_column)
    if camera.from_images:
        return robot2, camera.series
    cam2 = _reread(camera.series, "camera", rep.camera_units, rep.camera_rotation,
                   rep.camera_inverted, cfg.camera_poses.time_column)
    return robot2, PoseSeries(cam2.T, camera.series.t_s, camera.series.names, cam2.source, cam2.form,
                              "camera")


def metric_camera(cfg, robot_c: PoseSeries, camera: CameraSide, cam_c: PoseSeries, by: str,
                  offset: dict | None, setup: Setup):
    """With `camera_scale: free`: (the camera series with its translations scaled to metres, the
    scale's figures), the scale estimated with X on the pairs under the decided reading
    (pipeline.solve.scale); (cam_c, None) when the camera is metric."""
    from pipeline.solve.scale import estimate_camera_scale, scaled

    if cfg.camera_scale != "free":
        return cam_c, None
    p = _pair(robot_c, camera, by, 0.0 if offset is None else offset["offset_s"], cfg, series=cam_c)
    if len(p) < MIN_SAMPLES + 1:
        raise too_few(paired_samples(camera, p), "with a free camera scale")
    est = estimate_camera_scale(p.T_base_tcp, p.T_cam_board, setup.value, seed=cfg.seed)
    return replace(cam_c, T=scaled(cam_c.T, est["scale"])), est


# --------------------------------------------------------------------------------- 3. time

def refine_offset(robot: PoseSeries, camera: CameraSide, cam_series: PoseSeries,
                  setup: Setup) -> dict:
    """The offset refined jointly with X under the decided reading (pipeline.associate.timesync)."""
    from pipeline.associate.timesync import estimate_offset

    cam_T, cam_t = _camera_stream(camera, cam_series)
    est = estimate_offset(robot.T, robot.t_s, cam_T, cam_t, setup=setup.value)
    return {"offset_s": est.offset_s, "estimated": True, "std_s": est.std_s,
            "ci_s": list(est.ci_s), "coarse_offset_s": est.coarse_offset_s, "gap_s": est.gap_s,
            "method": est.method, "diagnostics": plain(est.diagnostics)}


# --------------------------------------------------------------------------------- samples

def paired_samples(camera: CameraSide, p) -> Samples:
    """Every camera sample; the paired usable ones get their robot pose (and the camera pose of
    the decided reading), the usable unpaired ones the Reason `unpaired`."""
    at = {int(c): k for k, c in enumerate(p.camera_index)}
    items = []
    for i, s in enumerate(camera.samples):
        if not s.used:
            items.append(s)
        elif i in at:
            k = at[i]
            items.append(replace(s, T_base_tcp=p.T_base_tcp[k], T_cam_board=p.T_cam_board[k],
                                 robot_index=None if p.robot_index is None else int(p.robot_index[k]),
                                 t_robot_s=None if p.t_query_s is None else float(p.t_query_s[k])))
        else:
            why = p.reasons.get(s.name, p.reasons.get(i, "no robot pose for this sample"))
            items.append(s.drop(Reason("unpaired", str(why))))
    return Samples(items)


# ------------------------------------------------------------------------------- 4. filters

def filter_duplicates(cfg, samples: Samples, camera: CameraSide, robot: PoseSeries,
                      by: str, offset: dict | None) -> Samples:
    """Identical images, repeated time stamps, near-identical poses, and (images paired by time
    from a dense robot log at a given or irrelevant offset) images taken while the robot moved fast."""
    from pipeline.associate import dedup

    used = samples.used
    if not used:
        return samples
    names = [s.name for s in used]
    checks = []
    if camera.from_images and all(s.sha256 for s in used):
        checks.append(dedup.identical_images([s.sha256 for s in used], names=names))
    if all(s.t_s is not None for s in used):
        checks.append(dedup.repeated_timestamps([s.t_s for s in used], names=names))
    checks.append(dedup.near_identical_poses(samples.T_base_tcp, min_rot_deg=cfg.dedup.min_rot_deg,
                                             min_trans_m=cfg.dedup.min_trans_m, names=names))
    if camera.from_images and by == "time" and robot.t_s is not None and \
            len(robot) > 2 * len(camera.samples) and not (offset or {}).get("estimated"):
        checks.append(dedup.moving_fast(robot.T, robot.t_s, [s.t_robot_s for s in used],
                                        max_linear_m_s=cfg.dedup.max_linear_m_s,
                                        max_angular_deg_s=cfg.dedup.max_angular_deg_s, names=names))
    return samples.drop(*dedup.combine(*checks))


def check_pairs(cfg, samples: Samples, setup: Setup) -> tuple[Samples, dict | None]:
    """The pair-integrity check (pipeline.associate.pair_check): evidently wrong pairs stop the
    run (SyncError, exit 3, with figures); a few mispaired samples are dropped with a Reason."""
    from pipeline.associate.pair_check import check_pairing

    if not cfg.pair_check or len(samples.used) < MIN_SAMPLES:
        return samples, None
    pc = check_pairing(samples.T_base_tcp, samples.T_cam_board, setup.value, on_fail="return")
    doc = {"verdict": pc.verdict, "message": pc.message, "figures": plain(pc.figures)}
    if pc.verdict == "wrong":
        raise wrong_pairs(pc)
    if pc.verdict == "suspect":
        samples = samples.drop(*pc.keep_mask())
    return samples, doc


def wrong_pairs(pc) -> SyncError:
    """The refusal (exit 3) of a pairing the pair check finds evidently wrong, with its figures."""
    return SyncError(f"the robot/camera pairs do not fit together ({pc.message}); check pair_by "
                     "and the order, names or times of the poses", pc.figures)


def speed_trace(robot: PoseSeries, samples: Samples) -> dict | None:
    """The robot's speed over its log, thinned for the report's time-alignment plot."""
    from pipeline.associate.dedup import robot_speed

    if robot.t_s is None or len(robot) <= 10:
        return None
    t_grid = np.linspace(robot.t_s[0], robot.t_s[-1], min(1500, len(robot)))
    lin, ang, ok = robot_speed(robot.T, robot.t_s, t_grid)
    return plain({"t_s": t_grid[ok], "linear_m_s": lin[ok], "angular_deg_s": np.degrees(ang[ok]),
                  "image_t_robot_s": [s.t_robot_s for s in samples],
                  "images": [s.name for s in samples]})


# ------------------------------------------------------------------------------- the stage

def associate(cfg: CalibrationConfig, robot_side: RobotSide, camera: CameraSide) -> Association:
    """Steps 1-4 of the module docstring; raises SolveError/SyncError (exit 3) with figures where
    the data cannot be associated, InputError (exit 2) for contradictory or ambiguous files."""
    robot = robot_side.series
    by, why = choose_pair_by(cfg, robot, camera)
    offset = first_offset(cfg, robot, camera) if by == "time" else None
    p_used = _pair(robot, camera, by, 0.0 if offset is None else offset["offset_s"], cfg)
    if len(p_used) < MIN_SAMPLES:
        raise too_few(paired_samples(camera, p_used), "(after pairing)")
    rep = decide_conventions(cfg, robot, camera, p_used)
    setup = Setup(rep.setup) if rep is not None else (cfg.setup or Setup.EYE_IN_HAND)
    robot_c, cam_c = canonical_series(cfg, robot, camera, rep)
    cam_c, scale = metric_camera(cfg, robot_c, camera, cam_c, by, offset, setup)
    if offset is not None and offset["estimated"]:
        offset = refine_offset(robot_c, camera, cam_c, setup)
    p_used = _pair(robot_c, camera, by, 0.0 if offset is None else offset["offset_s"], cfg,
                    series=cam_c)
    samples = paired_samples(camera, p_used)
    samples = filter_duplicates(cfg, samples, camera, robot_c, by, offset)
    samples, pc = check_pairs(cfg, samples, setup)
    if len(samples.used) < MIN_SAMPLES:
        raise too_few(samples, "(after the filters)")
    pairing = {**plain(p_used.summary()), "by": by, "why": why, "robot_samples": len(robot),
               "camera_samples": len(camera.samples), "robot_form": plain(robot_c.form)}
    if scale is not None:
        pairing["camera_scale"] = plain(scale)
    pairing["notes"] = [f"pair-by {by} ({why})"] + [n for n in pairing.get("notes", [])
                                                     if not n.startswith("pair-by ")]
    return Association(
        samples=samples, setup=setup, pairing=pairing, time_offset=offset,
        conventions=None if rep is None else plain(rep.summary()), pair_check=pc,
        speed_trace=speed_trace(robot_c, samples) if by == "time" else None,
        notes=[] if rep is None else [rep.describe(), *rep.notes],
        warnings=[] if rep is None else list(rep.warnings))

