"""The bare-OpenCV baseline of `handeye bench pipeline --fresh-process`: the calls a hand-eye job
needs and nothing else, as a user would write them in one script.

Run as `python3 -m pipeline.bench.bare_script CONFIG.yaml OUT.yaml`: it reads the config's board,
images folder and robot pose file (CSV with a header: image, x, y, z, rx, ry, rz in metres and
radians, as the rendered sets write them), decodes every image, detects the ChArUco board, calibrates
the camera, solves PnP per view, runs `cv2.calibrateHandEye` (Park) and writes the answer as YAML.
It imports only cv2, numpy and yaml (this module imports nothing else from the project), so its
process cost is the floor that `handeye calibrate` is measured against.  With `--times` it prints
the CPU seconds of its own steps as JSON (`handeye bench pipeline --fresh-process --stages`).
`bare_script.py --calls DATASET` makes only the calls `handeye bench pipeline` compares against
(`bare_calls`: detection, calibrateCamera, solvePnP; no hand-eye, no file written).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

T_START = time.process_time()           # the interpreter's own start-up
import cv2  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402
T_IMPORTS = time.process_time() - T_START


def _board(spec: dict):
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec["dictionary"]))
    board = cv2.aruco.CharucoBoard((int(spec["squares_x"]), int(spec["squares_y"])),
                                   float(spec["square_length_m"]), float(spec["marker_length_m"]),
                                   dictionary)
    board.setLegacyPattern(bool(spec.get("legacy_pattern", False)))
    return board


def _robot_poses(path: Path) -> dict[str, np.ndarray]:
    rows = [line.split(",") for line in path.read_text().splitlines()[1:] if line.strip()]
    return {Path(r[0]).stem: np.array([float(v) for v in r[1:7]]) for r in rows}


def bare_calls(dataset: Path, grey: bool = False) -> dict:
    """Wall seconds of the bare OpenCV calls on a rendered set (`dataset/board.yaml`,
    `dataset/images/*.png`): detection (imread + detectBoard per image), calibrateCamera on the
    detections, solvePnP per image.

    `cv2.imread(path)` as a user writes it (colour decode, as pipeline.bench.detect's bare calls and
    the pipeline's own detector do: decoding straight to grey is faster but moves marginal
    corners); `grey` decodes with IMREAD_GRAYSCALE instead, the cheapest possible reading."""
    board = _board(yaml.safe_load((dataset / "board.yaml").read_text()))
    det = cv2.aruco.CharucoDetector(board)
    corners3d = np.asarray(board.getChessboardCorners(), np.float32)
    files = sorted((dataset / "images").glob("*.png"))
    t0 = time.perf_counter()
    objs, imgs, size = [], [], None
    for p in files:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) if grey else cv2.imread(str(p))
        size = (img.shape[1], img.shape[0])
        cc, ci = det.detectBoard(img)[:2]
        if ci is not None and len(ci) >= 6:
            objs.append(corners3d[ci.ravel()])
            imgs.append(cc.reshape(-1, 1, 2).astype(np.float32))
    t1 = time.perf_counter()
    rms, K, dist, _, _ = cv2.calibrateCamera(objs, imgs, size, None, None)
    t2 = time.perf_counter()
    for o, i in zip(objs, imgs):
        cv2.solvePnP(o, i, K, dist)
    t3 = time.perf_counter()
    return {"detect_s": t1 - t0, "calibrate_s": t2 - t1, "pnp_s": t3 - t2, "total_s": t3 - t0,
            "views": len(objs), "images": len(files), "rms_px": float(rms)}


def main(config_path: str, out_path: str) -> dict:
    """Decode, detect, calibrate, PnP, hand-eye, write: the bare job.  Returns the CPU seconds of
    each OpenCV call it makes (`calls`, summed over the images) and of the whole (`main`)."""
    calls = dict.fromkeys(("imread", "calibrateCamera", "solvePnP", "calibrateHandEye"), 0.0)
    t_main = time.process_time()
    cfg_file = Path(config_path)
    cfg = yaml.safe_load(cfg_file.read_text())
    base = cfg_file.parent
    board_spec = yaml.safe_load((base / cfg["board"]).read_text())
    board = _board(board_spec)
    detector = cv2.aruco.CharucoDetector(board)
    corners3d = np.asarray(board.getChessboardCorners(), np.float32)
    robot_file = cfg["robot_poses"]["path"] if isinstance(cfg["robot_poses"], dict) else cfg["robot_poses"]
    robot = _robot_poses(base / robot_file)
    names, objs, imgs, size = [], [], [], None
    for p in sorted((base / cfg["images"]).iterdir()):
        c0 = time.process_time()
        img = cv2.imread(str(p))
        calls["imread"] += time.process_time() - c0
        if img is None:
            continue
        size = (img.shape[1], img.shape[0])
        cc, ci = detector.detectBoard(img)[:2]
        if ci is not None and len(ci) >= 6 and p.stem in robot:
            names.append(p.stem)
            objs.append(corners3d[ci.ravel()])
            imgs.append(cc.reshape(-1, 1, 2).astype(np.float32))
    c0 = time.process_time()
    rms, K, dist, _, _ = cv2.calibrateCamera(objs, imgs, size, None, None)
    calls["calibrateCamera"] = time.process_time() - c0
    R_t2b, t_t2b, R_b2c, t_b2c = [], [], [], []
    for name, o, i in zip(names, objs, imgs):
        c0 = time.process_time()
        _, rvec, tvec = cv2.solvePnP(o, i, K, dist)
        calls["solvePnP"] += time.process_time() - c0
        R_b2c.append(cv2.Rodrigues(rvec)[0])
        t_b2c.append(tvec)
        pose = robot[name]
        R_t2b.append(cv2.Rodrigues(pose[3:6])[0])
        t_t2b.append(pose[:3].reshape(3, 1))
    c0 = time.process_time()
    R, t = cv2.calibrateHandEye(R_t2b, t_t2b, R_b2c, t_b2c, method=cv2.CALIB_HAND_EYE_PARK)
    calls["calibrateHandEye"] = time.process_time() - c0
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, t.ravel()
    Path(out_path).write_text(yaml.safe_dump({"T_tcp_cam": X.tolist(), "rms_px": float(rms),
                                              "K": K.tolist(), "views": len(names)}))
    spent = time.process_time() - t_main
    return {"calls": calls, "main": spent, "detect_and_rest": spent - sum(calls.values())}


if __name__ == "__main__":
    if sys.argv[1] == "--calls":
        bare_calls(Path(sys.argv[2]))
        sys.exit()
    times = main(sys.argv[1], sys.argv[2])
    if "--times" in sys.argv[3:]:
        import json
        import resource

        ru = resource.getrusage(resource.RUSAGE_SELF)
        print(json.dumps({"interpreter": T_START, "imports": T_IMPORTS, **times,
                          "process_cpu": ru.ru_utime + ru.ru_stime}))
