"""Render a planar calibration board as seen by a distorting pinhole camera: the ground truth the
project's tests and examples are built on.

Frames and units: `T_cam_board` maps board points (metres, board frame of docs/conventions.md:
origin at the board's top-left corner, x along the first row, y down the board, z into it) into the
camera's OpenCV optical frame.  Pixels follow OpenCV: the centre of pixel (col, row) is at (col, row), so
pixel (0, 0) covers [-0.5, 0.5)^2.  The board texture uses the same convention: texel i of a
texture with `px_per_m` texels per metre covers board x in [i, i + 1) / px_per_m (plus its offset).

Method (no forward warping, so no distortion inversion error): every output sub-pixel sample is
turned into a viewing ray by undistorting its pixel coordinate (`cv2.undistortPoints`, iterated to
1e-12), the ray is intersected with the board plane, and the board texture is sampled there with
`cv2.remap` (bilinear).  Anti-aliasing by `supersample`^2 samples per pixel averaged (box filter), on
a texture chosen from a 2x pyramid so texels are not much finer than the samples.  Then optical
blur (Gaussian), uneven light (smooth gain field), sensor noise, 8-bit quantisation.  All
randomness comes from the `rng` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.images.board import load_board
from pipeline.images.board_image import board_image
from pipeline.images.camera import CameraModel

# Reflectance of ink and paper: real prints never reach 0 or 1, and a margin keeps noise unclipped.
INK, PAPER = 0.07, 0.90


@dataclass(frozen=True)
class BoardTexture:
    """The board's face as reflectance images.  `levels` is a list of (image float32 HxW in [0, 1],
    px_per_m), finest first, each level half the previous; `x0_m, y0_m` the board-frame coordinates of
    the textured area's top-left edge (negative: the white margin around the board), `size_m` (w, h)
    of the textured area."""

    levels: tuple
    x0_m: float
    y0_m: float
    size_m: tuple

    def __post_init__(self):
        if not self.levels:
            raise ValueError("BoardTexture needs at least one level")
        for img, ppm in self.levels:
            if img.ndim != 2 or ppm <= 0:
                raise ValueError("BoardTexture levels must be 2D images with px_per_m > 0")


def pattern_origin_m(board) -> tuple[float, float]:
    """Board-frame (x, y) in metres of the printed pattern's top-left corner, derived from the
    board's own object points (so it follows `pipeline.images.board`'s frame): for square boards one
    square before the first inner corner, for marker boards the first marker's corner."""
    spec = load_board(board)
    _, pts = spec.object_points()
    x, y = float(pts[:, 0].min()), float(pts[:, 1].min())
    if spec.type in ("charuco", "chessboard"):
        x, y = x - spec.square_length_m, y - spec.square_length_m
    return x, y


def board_texture(board, px_per_m: float = 6000.0, margin_m: float | None = None,
                  levels: int = 4) -> BoardTexture:
    """Texture of `board` (BoardSpec, mapping or path; every board type) at about `px_per_m`
    texels per metre, with a white paper margin (default: half a square or one marker length,
    enough for the detector's quiet zone).  `px_per_m` is adjusted so a square (or marker) spans a
    whole number of texels: the pattern edges then fall exactly on texel edges."""
    spec = load_board(board)
    unit = spec.square_length_m if spec.square_length_m is not None else spec.marker_length_m
    ppm = max(1, int(round(unit * px_per_m))) / unit
    if spec.type == "aruco-grid":
        # generateImage places grid markers on whole pixels: pick a texel size making both the
        # marker length and the separation (near) whole numbers of texels.
        L, sep = spec.marker_length_m, spec.marker_separation_m
        n0 = max(1, int(round(L * px_per_m)))
        for n in range(n0, 3 * n0):
            k = sep * n / L
            if abs(k - round(k)) < 1e-3 and round(k) >= 1:
                ppm = n / L
                break
    if margin_m is None:
        margin_m = 0.5 * unit if spec.type in ("charuco", "chessboard") else unit
    x_min, y_min = pattern_origin_m(spec)
    face, info = board_image(spec, dpi=None, px_per_m=ppm, margin_m=margin_m)
    m_px = int(round(margin_m * ppm))
    refl = (INK + (PAPER - INK) * (face.astype(np.float32) / 255.0)).astype(np.float32)
    out = [(refl, ppm)]
    for _ in range(levels - 1):
        img, p = out[-1]
        if min(img.shape) < 64:
            break
        # Pad odd sizes with paper on the right/bottom: the origin (top-left) stays put.
        img = cv2.copyMakeBorder(img, 0, img.shape[0] % 2, 0, img.shape[1] % 2,
                                 cv2.BORDER_CONSTANT, value=PAPER)
        # INTER_AREA halving keeps the texel-edge convention: new texel i = old texels 2i, 2i+1.
        out.append((cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2),
                               interpolation=cv2.INTER_AREA), p / 2.0))
    x0 = x_min - m_px / ppm
    y0 = y_min - m_px / ppm
    return BoardTexture(tuple(out), x0, y0, (refl.shape[1] / ppm, refl.shape[0] / ppm))


class Renderer:
    """Renders views of textures through one camera.  The camera's sub-pixel rays are computed
    once (the expensive undistortion) and reused for every view."""

    def __init__(self, camera: CameraModel, supersample: int = 3):
        if camera.width is None or camera.height is None:
            raise ValueError("the renderer needs the camera's image size")
        self.camera = camera
        self.S = int(supersample)
        W, H, S = camera.width, camera.height, self.S
        # Sample s of pixel c sits at c - 0.5 + (s + 0.5) / S: centred on the pixel centre c.
        u = (np.arange(W * S) + 0.5) / S - 0.5
        v = (np.arange(H * S) + 0.5) / S - 0.5
        uu, vv = np.meshgrid(u, v)
        xy = camera.normalize(np.stack([uu.ravel(), vv.ravel()], axis=1))
        self.x = xy[:, 0].reshape(H * S, W * S)
        self.y = xy[:, 1].reshape(H * S, W * S)

    def board_coordinates(self, T_cam_board: np.ndarray):
        """Board-plane (X, Y) in metres hit by each sample's ray, and the mask of rays that hit the
        plane in front of the camera."""
        T = np.asarray(T_cam_board, dtype=float)
        R, t = T[:3, :3], T[:3, 3]
        n = R[:, 2]
        nd = n[0] * self.x + n[1] * self.y + n[2]
        nt = float(n @ t)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = nt / nd
        front = np.isfinite(lam) & (lam > 0)
        lam = np.where(front, lam, 0.0)
        r1, r2 = R[:, 0], R[:, 1]
        X = lam * (r1[0] * self.x + r1[1] * self.y + r1[2]) - float(r1 @ t)
        Y = lam * (r2[0] * self.x + r2[1] * self.y + r2[2]) - float(r2 @ t)
        return X, Y, front, lam

    def render(self, texture: BoardTexture, T_cam_board: np.ndarray, rng: np.random.Generator, *,
               blur_sigma_px: float = 0.5, noise_sigma: float = 1.5, light: float = 0.25,
               clutter: bool = True, exposure: float = 235.0, background=None,
               quantize: bool = True) -> np.ndarray:
        """One 8-bit grey image (height, width).  `light` is the depth of the uneven-light gain
        field (0: uniform), `noise_sigma` the sensor noise in grey levels, `blur_sigma_px` the optical
        blur; `background` an optional float image (height, width) in [0, 1] replacing the clutter."""
        cam, S = self.camera, self.S
        W, H = cam.width, cam.height
        X, Y, front, lam = self.board_coordinates(T_cam_board)
        # Texels per sample on the board: pick the pyramid level with about one texel per sample.
        R = np.asarray(T_cam_board, dtype=float)[:3, :3]
        mask0 = front & (X >= texture.x0_m) & (Y >= texture.y0_m) & \
            (X < texture.x0_m + texture.size_m[0]) & (Y < texture.y0_m + texture.size_m[1])
        if mask0.any():
            depth = np.median(lam[mask0])
            cos = max(abs(R[2, 2]), 0.2)
            footprint_m = depth / (cam.fx * S) / np.sqrt(cos)
        else:
            footprint_m = 0.0
        img_tex, ppm = texture.levels[0]
        for lvl, p in texture.levels:
            if footprint_m * p >= 0.75:
                img_tex, ppm = lvl, p
        mapx = ((X - texture.x0_m) * ppm - 0.5).astype(np.float32)
        mapy = ((Y - texture.y0_m) * ppm - 0.5).astype(np.float32)
        mapx[~front] = -10.0
        mapy[~front] = -10.0
        board = cv2.remap(img_tex, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=-1.0)
        # Texel edges: the bilinear border blends with the -1 border value; treat any sample whose
        # footprint touches outside the texture as background, blended by the supersampling.
        inside = mask0 & (board >= 0.0)
        if background is None:
            background = make_clutter(W, H, rng) if clutter else np.full((H, W), 0.45, np.float32)
        bg = cv2.resize(np.asarray(background, np.float32), (W * S, H * S),
                        interpolation=cv2.INTER_LINEAR)
        scene = np.where(inside, board, bg).astype(np.float32)
        # Box filter: mean of the S x S samples of each pixel.
        img = scene.reshape(H, S, W, S).mean(axis=(1, 3))
        if light > 0:
            img = img * light_field(W, H, rng, light)
        if blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px, borderType=cv2.BORDER_REFLECT)
        img = img * exposure
        if noise_sigma > 0:
            img = img + rng.normal(0.0, noise_sigma, img.shape)
        if not quantize:
            return img.astype(np.float64)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def light_field(W: int, H: int, rng: np.random.Generator, depth: float = 0.25) -> np.ndarray:
    """Smooth multiplicative gain in [1 - depth, 1]: a linear gradient plus a broad light spot."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    xx /= max(W - 1, 1)
    yy /= max(H - 1, 1)
    a = rng.uniform(-1, 1, 2)
    grad = a[0] * (xx - 0.5) + a[1] * (yy - 0.5)
    cx, cy = rng.uniform(0.1, 0.9, 2)
    s = rng.uniform(0.3, 0.7)
    spot = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    g = 0.5 * grad + spot
    g = (g - g.min()) / max(float(g.max() - g.min()), 1e-9)
    return (1.0 - depth + depth * g).astype(np.float32)


def make_clutter(W: int, H: int, rng: np.random.Generator, n_shapes: int = 40) -> np.ndarray:
    """A busy but board-free background (reflectance in [0, 1]): smooth shading, ellipses, bars and
    lines of random grey levels."""
    low = rng.uniform(0.2, 0.7, (4, 6)).astype(np.float32)
    bg = cv2.resize(low, (W, H), interpolation=cv2.INTER_CUBIC)
    for _ in range(n_shapes):
        g = float(rng.uniform(0.05, 0.95))
        kind = rng.integers(0, 3)
        c = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        if kind == 0:
            axes = (int(rng.integers(5, W // 6)), int(rng.integers(5, H // 6)))
            cv2.ellipse(bg, c, axes, float(rng.uniform(0, 180)), 0, 360, g, -1, cv2.LINE_AA)
        elif kind == 1:
            c2 = (int(rng.integers(0, W)), int(rng.integers(0, H)))
            cv2.line(bg, c, c2, g, int(rng.integers(1, 8)), cv2.LINE_AA)
        else:
            w2, h2 = int(rng.integers(5, W // 8)), int(rng.integers(5, H // 8))
            box = cv2.boxPoints(((c[0], c[1]), (w2, h2), float(rng.uniform(0, 90))))
            cv2.fillConvexPoly(bg, np.round(box).astype(np.int32), g, cv2.LINE_AA)
    bg = cv2.GaussianBlur(bg, (0, 0), 1.0)
    return np.clip(bg, 0.0, 1.0).astype(np.float32)


def render_board(texture: BoardTexture, camera: CameraModel, T_cam_board: np.ndarray,
                 rng: np.random.Generator, supersample: int = 3, **kwargs) -> np.ndarray:
    """One view (see `Renderer.render`); build a `Renderer` yourself to render many views."""
    return Renderer(camera, supersample).render(texture, T_cam_board, rng, **kwargs)


def project_board_points(camera: CameraModel, T_cam_board: np.ndarray, points_board: np.ndarray):
    """(N, 3) board points (m) -> (N, 2) true pixel positions in the rendered image."""
    P = np.asarray(points_board, dtype=float).reshape(-1, 3)
    T = np.asarray(T_cam_board, dtype=float)
    return camera.project(P @ T[:3, :3].T + T[:3, 3])
