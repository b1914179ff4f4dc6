"""`handeye bench bag`: memory while a large ROS bag is calibrated (the bag streams: frames decoded
and detected as they are read, never all held).

What it does: writes a bag of about `size_bytes` in a temporary folder (stop-and-go eye-in-hand
stills from pipeline.sim.simulate: `n_poses` board views rendered once with pipeline.sim.render,
each held for several frames with fresh sensor noise, bgr8 raw images at `width` x `height`, tf at
500 Hz throughout, camera_info), then runs `handeye calibrate BAG` on it in a fresh process and
reads that process's peak resident set size at its end (/proc's VmHWM; `peak_rss_kb`).  The same is done on a bag an eighth of the size, so the printout shows how the peak scales
with the bag: flat means streaming.  It also reports the peak of the bag stage alone (reading,
decoding, detecting) and the bag and image sizes, so the figures can be judged.

Units: bytes, MB (10^6 bytes), seconds.  Not a test: it takes minutes at the default 2 GB.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

DEFAULT_SIZE = 2_000_000_000
TF_HZ = 500.0
CAM_HZ = 30.0
HOLD_GAP_S = 1.0            # the robot moves 1 s between views


@dataclass(frozen=True)
class BagBenchConfig:
    size_bytes: int = DEFAULT_SIZE
    kind: str = "mcap"
    width: int = 1920
    height: int = 1200
    n_poses: int = 24
    seed: int = 0
    small_fraction: float = 0.125

    def __post_init__(self):
        if self.size_bytes < 20_000_000:
            raise ValueError(f"size must be at least 20 MB, got {self.size_bytes} bytes")
        if self.kind not in ("ros1", "sqlite3", "mcap"):
            raise ValueError(f"kind must be ros1, sqlite3 or mcap, got {self.kind!r}")
        if self.width < 320 or self.height < 240 or self.n_poses < 5:
            raise ValueError("image size must be at least 320x240 and n_poses at least 5")


def _camera(cfg: BagBenchConfig):
    from pipeline.images.camera import CameraModel

    W, H = cfg.width, cfg.height
    return CameraModel.from_params(1.1 * W, 1.1 * W, W / 2 - 0.5, H / 2 - 0.5,
                                   [-0.1, 0.08, 0.0, 0.0, 0.0], W, H)


def _robot_path(P: np.ndarray, t_hold: np.ndarray, hold_s: float, t_ns0: int):
    """tf stamps (ns) at TF_HZ and T_base_tcp there: still during each hold, slerp between."""
    from pipeline.associate.interpolate import interpolate_poses

    knots_t = np.stack([t_hold - 0.1, t_hold + hold_s + 0.1], axis=1).reshape(-1)
    knots_T = np.repeat(P, 2, axis=0)
    t = np.arange(knots_t[0], knots_t[-1], 1.0 / TF_HZ)
    return t_ns0 + np.round(t * 1e9).astype(np.int64), interpolate_poses(knots_T, knots_t, t).T


def write_bench_bag(path: Path, cfg: BagBenchConfig, size_bytes: int, echo=None) -> dict:
    """The bench bag at `path` (see the module docstring); returns its figures."""
    import cv2

    from pipeline.bags.writer import T0_NS, BagWriter, write_robot_tf
    from pipeline.sim.render import Renderer, board_texture
    from pipeline.sim.simulate import simulate_poses

    frame_bytes = cfg.width * cfg.height * 3
    n_frames = max(5, int(size_bytes // frame_bytes))
    n_poses = min(cfg.n_poses, n_frames)
    per_pose = np.diff(np.arange(n_poses + 1) * n_frames // n_poses)    # frames of each view
    hold_s = int(per_pose.max()) / CAM_HZ
    camera = _camera(cfg)
    board = board_path()
    truth = simulate_poses(cfg.seed, "eye-in-hand", n_poses, board=board, camera=camera)
    t_hold = 0.5 + np.arange(n_poses) * (hold_s + HOLD_GAP_S)
    rng = np.random.default_rng(cfg.seed)
    ren = Renderer(camera, supersample=1)
    tex = board_texture(board, px_per_m=float(np.clip(camera.fx / 0.3, 1000, 20000)))
    written = 0
    with BagWriter(path, cfg.kind) as w:
        t_tf, T_tf = _robot_path(truth.T_base_tcp, t_hold, hold_s, T0_NS)
        write_robot_tf(w, t_tf, T_tf)
        for k in range(n_poses):
            base = ren.render(tex, truth.T_cam_board[k], rng, noise_sigma=0.0).astype(np.int16)
            for j in range(int(per_pose[k])):
                grey = np.clip(base + rng.integers(-2, 3, base.shape, dtype=np.int16), 0, 255)
                bgr = cv2.cvtColor(grey.astype(np.uint8), cv2.COLOR_GRAY2BGR)
                t_ns = T0_NS + int(round((t_hold[k] + j / CAM_HZ) * 1e9))
                w.write("/camera/image_raw", "sensor_msgs/msg/Image", t_ns, w.image(t_ns, bgr, "bgr8"))
                w.write("/camera/camera_info", "sensor_msgs/msg/CameraInfo", t_ns,
                        w.camera_info(t_ns, camera))
                written += 1
            if echo:
                echo(f"bench bag: wrote view {k + 1}/{n_poses} ({written} frames)")
    return {"frames": written, "tf_messages": int(len(t_tf)), "bag_bytes": _size(path),
            "frame_bytes": frame_bytes}


def board_path() -> Path:
    return Path(__file__).resolve().parents[2] / "examples" / "eye_in_hand" / "board.yaml"


def _size(path: Path) -> int:
    return path.stat().st_size if path.is_file() else sum(p.stat().st_size for p in path.iterdir())


def _child(mode: str, bag: str, out: str) -> dict:
    """Run in a fresh process: `calibrate` (the whole command) or `stream` (the bag stage alone);
    its own peak RSS."""
    t0 = time.perf_counter()
    if mode == "calibrate":
        from pipeline.core.errors import HandEyeError
        from pipeline.run.calibration import Outputs, run_calibration
        from pipeline.run.config import config_from_mapping

        cfg = config_from_mapping({"bag": bag, "board": str(board_path()),
                                   "bootstrap": {"count": 20}}, ".")
        try:
            run_calibration(cfg, Outputs.folder(out, report=False))     # as `handeye calibrate`
            code = 0
        except HandEyeError as exc:
            code = exc.exit_code
    else:
        from pipeline.bags.source import detect_frames, scan
        from pipeline.images.board import load_board
        from pipeline.run.config import config_from_mapping

        cfg = config_from_mapping({"bag": bag, "board": str(board_path())}, ".")
        items = detect_frames(scan(cfg), load_board(board_path()))
        code = 0 if any(d.ok for d, _ in items) else 3
    return {"mode": mode, "exit": code, "peak_rss_mb": peak_rss_kb() * 1024 / 1e6,
            "seconds": time.perf_counter() - t0}


def peak_rss_kb() -> int:
    """This process's peak resident set size, KiB: /proc's VmHWM (its own memory map's high-water
    mark), else getrusage's ru_maxrss (which Linux carries over an exec from the parent process,
    so a child started by a large parent would report the parent's peak)."""
    import resource

    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def _measure(mode: str, bag: Path, out: Path) -> dict:
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = subprocess.run([sys.executable, "-m", "pipeline.bench.bag", mode, str(bag), str(out)],
                       capture_output=True, text=True, env=env, cwd=str(root))
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if r.returncode != 0 or not lines:
        return {"mode": mode, "exit": r.returncode, "error": (r.stderr or r.stdout)[-400:]}
    return json.loads(lines[-1])


def run_bag_bench(cfg: BagBenchConfig, work_dir: Path | None = None, echo=None) -> dict:
    """Write the small and the full bag in a temporary folder (removed after), measure both."""
    say = echo or (lambda s: None)
    rows = []
    with tempfile.TemporaryDirectory(prefix="handeye-bench-bag-", dir=work_dir) as tmp:
        for label, size in (("small", int(cfg.size_bytes * cfg.small_fraction)),
                            ("full", cfg.size_bytes)):
            bag = Path(tmp) / (f"{label}.bag" if cfg.kind == "ros1" else label)
            t0 = time.perf_counter()
            figs = write_bench_bag(bag, cfg, size, echo)
            figs["write_s"] = time.perf_counter() - t0
            say(f"bench bag: {label} bag written, {figs['bag_bytes'] / 1e6:.0f} MB; measuring")
            for mode in ("stream", "calibrate"):
                m = _measure(mode, bag, Path(tmp) / f"out_{label}")
                rows.append({"bag": label, **figs, **m})
            import shutil

            shutil.rmtree(bag, ignore_errors=True) if bag.is_dir() else bag.unlink()
    return {"config": asdict(cfg), "rows": rows}


def format_report(res: dict) -> str:
    lines = [f"{'bag':<6} {'MB':>7} {'frames':>6} {'stage':<10} {'exit':>4} {'peak RSS MB':>11} "
             f"{'seconds':>8}"]
    for r in res["rows"]:
        peak = f"{r['peak_rss_mb']:.0f}" if "peak_rss_mb" in r else "-"
        sec = f"{r['seconds']:.1f}" if "seconds" in r else "-"
        lines.append(f"{r['bag']:<6} {r['bag_bytes'] / 1e6:>7.0f} {r['frames']:>6} {r['mode']:<10} "
                     f"{r['exit']:>4} {peak:>11} {sec:>8}")
        if "error" in r:
            lines.append(f"       error: {r['error'].strip().splitlines()[-1] if r['error'].strip() else ''}")
    full = {r["mode"]: r for r in res["rows"] if r["bag"] == "full" and "peak_rss_mb" in r}
    small = {r["mode"]: r for r in res["rows"] if r["bag"] == "small" and "peak_rss_mb" in r}
    for mode in ("stream", "calibrate"):
        if mode in full and mode in small:
            d_mb = (full[mode]["bag_bytes"] - small[mode]["bag_bytes"]) / 1e6
            d_rss = full[mode]["peak_rss_mb"] - small[mode]["peak_rss_mb"]
            lines.append(f"{mode}: peak grows {d_rss:+.0f} MB for {d_mb:.0f} MB more bag "
                         f"({1000 * d_rss / max(d_mb, 1e-9):.1f} MB per GB of bag)")
    if "calibrate" in full:
        lines.append(f"target: peak under 1000 MB: "
                     f"{'PASS' if full['calibrate']['peak_rss_mb'] < 1000 else 'FAIL'} "
                     f"({full['calibrate']['peak_rss_mb']:.0f} MB on {full['calibrate']['bag_bytes'] / 1e6:.0f} MB)")
    return "\n".join(lines)


if __name__ == "__main__":  # the measured child process: MODE BAG OUT
    print(json.dumps(_child(sys.argv[1], sys.argv[2], sys.argv[3])))
