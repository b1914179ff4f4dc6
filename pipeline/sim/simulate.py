"""Synthetic hand-eye data sets with known ground truth: robot poses, board poses, rendered photos.

Frames and units (conventions.md): metres, radians; `T_a_b` maps frame-b points into frame a.
Eye-in-hand: unknown `X = T_tcp_cam`, fixed `T_base_board`, and for every view
`T_base_board == T_base_tcp[i] @ X @ T_cam_board[i]` exactly (up to float rounding).
Eye-to-hand: unknown `X = T_base_cam`, fixed `T_tcp_board`, and
`T_tcp_board == inv(T_base_tcp[i]) @ X @ T_cam_board[i]`.

Views are drawn around the board: the camera looks at a point near the board centre from 0.3-0.7 m
(scaled with the board), tilted 10-40 degrees off the board normal in spread-out azimuths, rolled
up to +-35 degrees about its optical axis and panned/tilted up to +-14 degrees so the board
also appears off-centre, the whole board inside the image.  Everything comes from
one `np.random.default_rng(seed)`: the same seed gives the same files, byte for byte.

Core: `simulate_poses(...) -> SimulatedPoses` (no I/O).  Shell: `simulate_dataset(out_dir, ...)`
writes board.yaml, camera.yaml (true intrinsics), robot.csv (`image,x,y,z,rx,ry,rz`: T_base_tcp, m,
rotation vector), camera_poses.csv (T_cam_board, true unless pose noise is asked for), images/ (when
rendering), ground_truth.yaml and config.yaml (calibration config, `pair_by: name`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core import se3
from pipeline.core.fileio import write_bytes_atomic, write_text_atomic
from pipeline.images.intrinsics import CameraModel, write_camera

SETUPS = ("eye-in-hand", "eye-to-hand")

DEFAULT_BOARD = {"type": "charuco", "dictionary": "DICT_5X5_100", "squares_x": 8, "squares_y": 6,
                 "square_length_m": 0.03, "marker_length_m": 0.022}


def default_camera(width: int = 960, height: int = 600) -> CameraModel:
    """A plausible 960x600 industrial camera (70 deg horizontal field) with mild barrel distortion."""
    s = width / 960.0
    return CameraModel.from_params(690.0 * s, 688.5 * s, 0.5 * (width - 1) + 4.3 * s,
                                   0.5 * (height - 1) - 2.7 * s,
                                   [-0.105, 0.082, 0.0006, -0.0004, -0.021], width, height)


@dataclass(frozen=True)
class SimulatedPoses:
    """Ground truth of one synthetic set.  `X` is T_tcp_cam (eye-in-hand) or T_base_cam
    (eye-to-hand); `T_fixed` is T_base_board or T_tcp_board respectively; `T_base_tcp` and
    `T_cam_board` are (n, 4, 4) true poses; `names` the image file names."""

    setup: str
    X: np.ndarray
    T_fixed: np.ndarray
    T_base_tcp: np.ndarray
    T_cam_board: np.ndarray
    names: tuple
    seed: int

    def __post_init__(self):
        if self.setup not in SETUPS:
            raise ValueError(f"setup must be one of {SETUPS}, got {self.setup!r}")
        n = len(self.names)
        if self.T_base_tcp.shape != (n, 4, 4) or self.T_cam_board.shape != (n, 4, 4):
            raise ValueError("T_base_tcp and T_cam_board must be (n, 4, 4) with n = len(names)")

    @property
    def name(self) -> str:
        return "T_tcp_cam" if self.setup == "eye-in-hand" else "T_base_cam"

    @property
    def fixed_name(self) -> str:
        return "T_base_board" if self.setup == "eye-in-hand" else "T_tcp_board"

    def chain_residual(self) -> tuple[float, float]:
        """Largest (rotation deg, translation mm) departure of the per-view fixed transform from
        `T_fixed`: zero up to rounding for the true poses."""
        T_robot = self.T_base_tcp if self.setup == "eye-in-hand" else se3.inv(self.T_base_tcp)
        fixed = T_robot @ self.X @ self.T_cam_board
        return (float(np.max(se3.rotation_error_deg(self.T_fixed, fixed))),
                float(np.max(se3.translation_error_mm(self.T_fixed, fixed))))


def _rot(axis: str, deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


def _board_extent(spec):
    """Corners (4, 3) of the printed pattern in the board frame, and its centre."""
    from pipeline.sim.render import pattern_origin_m
    w, h = spec.size_m
    x0, y0 = pattern_origin_m(spec)
    corners = np.array([[x0, y0, 0], [x0 + w, y0, 0], [x0 + w, y0 + h, 0], [x0, y0 + h, 0]])
    return corners, corners.mean(axis=0)


def sample_views(rng: np.random.Generator, n: int, spec, camera: CameraModel,
                 tilt_deg=(10.0, 40.0), roll_deg: float = 35.0, offcentre_deg: float = 14.0,
                 distance_m=None,
                 margin_px: float = 12.0, max_tries: int = 2000) -> np.ndarray:
    """(n, 4, 4) T_cam_board with the whole pattern (plus a margin) inside the image."""
    corners, centre = _board_extent(spec)
    size = max(spec.size_m)
    if distance_m is None:
        # Board filling roughly 35-75 % of the image width.
        d_fill = camera.fx * size / camera.width
        distance_m = (d_fill * 1.3, d_fill * 2.6)
    out = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > max_tries:
            raise RuntimeError(f"could only place {len(out)} of {n} views with the board in the image")
        k = len(out)
        # Stratified azimuths spread the tilt directions (and so the rotation axes) evenly.
        phi = 2 * np.pi * (k + rng.uniform(0.0, 1.0)) / n
        theta = np.deg2rad(rng.uniform(*tilt_deg))
        d = rng.uniform(*distance_m)
        target = centre + np.array([rng.uniform(-0.25, 0.25) * spec.size_m[0],
                                    rng.uniform(-0.25, 0.25) * spec.size_m[1], 0.0])
        # The camera sits on the board's front side (board z points away from it).
        p = target + d * np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                                   -np.cos(theta)])
        z = (target - p) / d
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        # Roll about the optical axis, then pan/tilt so the board lands off-centre too: corners
        # near the image edges are what pins the distortion down.
        R_board_cam = (np.stack([x, y, z], axis=1) @ _rot("z", rng.uniform(-roll_deg, roll_deg))
                       @ _rot("y", rng.uniform(-offcentre_deg, offcentre_deg))
                       @ _rot("x", rng.uniform(-offcentre_deg, offcentre_deg)))
        T_board_cam = se3.make_T(R_board_cam, p)
        T_cam_board = se3.inv(T_board_cam)
        pc = corners @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
        if np.any(pc[:, 2] <= 0.05):
            continue
        uv = camera.project(pc)
        # Check the pattern edges too (distortion bends them): sample along each side.
        edge = np.concatenate([np.linspace(corners[i], corners[(i + 1) % 4], 9) for i in range(4)])
        uv = camera.project(edge @ T_cam_board[:3, :3].T + T_cam_board[:3, 3])
        if np.all(uv[:, 0] > margin_px) and np.all(uv[:, 0] < camera.width - 1 - margin_px) and \
                np.all(uv[:, 1] > margin_px) and np.all(uv[:, 1] < camera.height - 1 - margin_px):
            out.append(T_cam_board)
    return np.stack(out)


def simulate_poses(seed: int = 0, setup: str = "eye-in-hand", n: int = 20, board=None,
                   camera: CameraModel | None = None, rng: np.random.Generator | None = None,
                   ext: str = "png", **view_kwargs) -> SimulatedPoses:
    """True poses of a data set (core, no I/O)."""
    from pipeline.images.board import load_board
    if setup not in SETUPS:
        raise ValueError(f"setup must be one of {SETUPS}, got {setup!r}")
    spec = load_board(board if board is not None else DEFAULT_BOARD)
    camera = camera or default_camera()
    rng = rng if rng is not None else np.random.default_rng(seed)
    _, centre = _board_extent(spec)
    # The unknown, drawn per seed: a camera offset by 5-12 cm with an arbitrary yaw and a few
    # degrees of tilt (eye-in-hand), or a camera on a stand looking at the workspace (eye-to-hand).
    if setup == "eye-in-hand":
        R = _rot("z", rng.uniform(-180, 180)) @ _rot("x", rng.uniform(-8, 8)) @ _rot("y", rng.uniform(-8, 8))
        t = rng.uniform(-1, 1, 3) * np.array([0.06, 0.06, 0.03]) + np.array([0.0, 0.0, 0.06])
        X = se3.make_T(R, t)
        # Board flat on the table, its z into the table.
        R_base_board = _rot("z", rng.uniform(-40, 40)) @ _rot("x", 180.0)
        T_fixed = se3.make_T(R_base_board, np.array([0.5, 0.05, 0.01]) - R_base_board @ centre)
    else:
        eye = np.array([0.3, -0.7, 0.6]) + rng.uniform(-0.05, 0.05, 3)
        target = np.array([0.45, 0.0, 0.25])
        z = (target - eye) / np.linalg.norm(target - eye)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        X = se3.make_T(np.stack([x, y, z], axis=1) @ _rot("z", rng.uniform(-5, 5)), eye)
        # Board on the flange, facing out along the tool z axis (board z = -tool z).
        R_tcp_board = _rot("x", 180.0) @ _rot("z", rng.uniform(-30, 30))
        T_fixed = se3.make_T(R_tcp_board, np.array([0.0, 0.0, 0.02]) - R_tcp_board @ centre)
    T_cam_board = sample_views(rng, n, spec, camera, **view_kwargs)
    if setup == "eye-in-hand":
        # T_base_tcp = T_base_board @ inv(T_cam_board) @ inv(X)
        T_base_tcp = T_fixed @ se3.inv(T_cam_board) @ se3.inv(X)
    else:
        # T_base_tcp = X @ T_cam_board @ inv(T_tcp_board)
        T_base_tcp = X @ T_cam_board @ se3.inv(T_fixed)
    names = tuple(f"img_{i:03d}.{ext}" for i in range(n))
    return SimulatedPoses(setup, X, T_fixed, T_base_tcp, T_cam_board, names, int(seed))


def perturb(T: np.ndarray, rng: np.random.Generator, rot_deg: float, trans_mm: float) -> np.ndarray:
    """Right-multiply each pose by a random small motion: isotropic Gaussian rotation (deg per axis)
    and translation (mm per axis)."""
    T = np.asarray(T, dtype=float)
    k = T.shape[0]
    w = rng.normal(0.0, np.deg2rad(rot_deg), (k, 3))
    v = rng.normal(0.0, trans_mm * 1e-3, (k, 3))
    return T @ se3.make_T(se3.so3_exp(w), v)


# ------------------------------------------------------------------------------------ shell



def pose_csv_text(names, T) -> str:
    """`image,x,y,z,rx,ry,rz` lines (m, UR rotation vector rad) of poses (n, 4, 4)."""
    rows = ["image,x,y,z,rx,ry,rz"]
    for name, p in zip(names, se3.ur_pose_from_T(T)):
        rows.append(name + "," + ",".join(f"{v:.10f}" for v in p))
    return "\n".join(rows) + "\n"


def _yaml(doc) -> str:
    import yaml
    return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120)


def _mat(T) -> list:
    return [[float(v) for v in row] for row in np.asarray(T)]


@dataclass(frozen=True)
class SimulatedDataset:
    """What `simulate_dataset` wrote: the true poses, the files, and the poses as written."""

    out_dir: Path
    truth: SimulatedPoses
    camera: CameraModel
    board: dict
    files: dict
    T_base_tcp_written: np.ndarray
    T_cam_board_written: np.ndarray


def simulate_dataset(out_dir, seed: int = 0, setup: str = "eye-in-hand", n: int = 20,
                     render: bool = True, board=None, camera: CameraModel | None = None,
                     robot_noise=(0.0, 0.0), camera_noise=(0.0, 0.0), supersample: int = 3,
                     image_options: dict | None = None, config_camera: bool = True,
                     image_format: str = "png", progress=None) -> SimulatedDataset:
    """Write a synthetic data set into `out_dir` (see the module docstring).

    `robot_noise`/`camera_noise`: (rotation deg, translation mm) Gaussian noise per axis added to the
    written robot.csv / camera_poses.csv (the ground truth stays exact).  With `render`, camera poses
    are written true (the images carry the measurement noise).  `config_camera`: whether config.yaml
    names camera.yaml (true intrinsics) or leaves the intrinsics to be estimated.  `progress`: an
    optional callable(i, n) after each image.
    """
    from pipeline.images.board import board_to_dict, load_board
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    spec = load_board(board if board is not None else DEFAULT_BOARD)
    camera = camera or default_camera()
    # Separate streams so adding noise or images never changes the poses of a seed.
    pose_rng, noise_rng, image_rng = (np.random.default_rng(s) for s in
                                      np.random.SeedSequence(seed).spawn(3))
    if image_format not in ("png", "jpg"):
        raise ValueError(f"image_format must be png or jpg, got {image_format!r}")
    truth = simulate_poses(seed, setup, n, spec, camera, rng=pose_rng, ext=image_format)
    T_robot = truth.T_base_tcp
    T_cam = truth.T_cam_board
    if robot_noise and (robot_noise[0] > 0 or robot_noise[1] > 0):
        T_robot = perturb(T_robot, noise_rng, *robot_noise)
    if not render and camera_noise and (camera_noise[0] > 0 or camera_noise[1] > 0):
        T_cam = perturb(T_cam, noise_rng, *camera_noise)
    board_doc = board_to_dict(spec)
    files = {}
    files["board"] = out / "board.yaml"
    write_text_atomic(files["board"], _yaml(board_doc))
    files["camera"] = write_camera(out / "camera.yaml", camera)
    files["robot"] = out / "robot.csv"
    write_text_atomic(files["robot"], pose_csv_text(truth.names, T_robot))
    files["camera_poses"] = out / "camera_poses.csv"
    write_text_atomic(files["camera_poses"], pose_csv_text(truth.names, T_cam))
    gt = {"setup": setup, "name": truth.name, "matrix": _mat(truth.X),
          truth.fixed_name: _mat(truth.T_fixed), "camera": camera.to_dict(), "seed": int(seed),
          "n": int(n), "board": board_doc,
          "noise": {"robot_rot_deg": float(robot_noise[0]), "robot_trans_mm": float(robot_noise[1]),
                    "camera_rot_deg": 0.0 if render else float(camera_noise[0]),
                    "camera_trans_mm": 0.0 if render else float(camera_noise[1])},
          "rendered": bool(render)}
    files["ground_truth"] = out / "ground_truth.yaml"
    write_text_atomic(files["ground_truth"], _yaml(gt))
    if render:
        import cv2
        img_dir = out / "images"
        img_dir.mkdir(exist_ok=True)
        views = render_views(truth.T_cam_board, spec, camera, image_rng, supersample,
                             image_options)
        for i, (name, img) in enumerate(zip(truth.names, views)):
            params = [cv2.IMWRITE_JPEG_QUALITY, 95] if image_format == "jpg" else []
            ok, buf = cv2.imencode("." + image_format, img, params)
            write_bytes_atomic(img_dir / name, buf.tobytes())  # each image complete as it appears
            if progress is not None:
                progress(i + 1, n)
        files["images"] = img_dir
        cfg = {"setup": setup, "images": "images/", "board": "board.yaml",
               "camera": "camera.yaml" if config_camera else None,
               "robot_poses": {"path": "robot.csv", "units": "m", "rotation": "rotvec",
                               "inverted": False, "time_column": None},
               "image_times": None, "pair_by": "name", "method": "new-mean",
               "ground_truth": "ground_truth.yaml"}
        if not config_camera:
            del cfg["camera"]
        files["config"] = out / "config.yaml"
        write_text_atomic(files["config"], _yaml(cfg))
    return SimulatedDataset(out, truth, camera, board_doc, files, T_robot, T_cam)


def render_views(T_cam_board, board, camera: CameraModel, rng: np.random.Generator,
                 supersample: int = 3, image_options: dict | None = None):
    """Yield one 8-bit grey image per pose of `T_cam_board` (n, 4, 4), with per-view random blur
    (0.35-0.9 px), noise (0.8-2.5 grey levels), uneven light and exposure, and background clutter;
    `image_options` overrides any of `Renderer.render`'s keywords for every view."""
    from pipeline.images.board import load_board
    from pipeline.sim.render import Renderer, board_texture
    spec = load_board(board)
    T_cam_board = np.asarray(T_cam_board, dtype=float).reshape(-1, 4, 4)
    tex = board_texture(spec, px_per_m=_texture_density(camera, T_cam_board, supersample))
    renderer = Renderer(camera, supersample)
    for T in T_cam_board:
        opts = {"blur_sigma_px": float(rng.uniform(0.35, 0.9)),
                "noise_sigma": float(rng.uniform(0.8, 2.5)),
                "light": float(rng.uniform(0.1, 0.4)),
                "exposure": float(rng.uniform(200, 245))}
        opts.update(image_options or {})
        yield renderer.render(tex, T, rng, **opts)


def _texture_density(camera: CameraModel, T_cam_board: np.ndarray, supersample: int) -> float:
    """Texels per metre giving about one texel per render sample at the nearest view."""
    z_min = float(np.min(T_cam_board[:, 2, 3]))
    return float(np.clip(camera.fx * supersample / max(z_min, 0.05), 1000.0, 20000.0))
