"""Renderer: exactness against projected ground truth, the pixel-centre convention, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core import se3
from pipeline.images.camera import CameraModel
from pipeline.sim.render import BoardTexture, Renderer, board_texture, project_board_points

CHESS = {"type": "chessboard", "squares_x": 8, "squares_y": 6, "square_length_m": 0.03}
CHARUCO = {"type": "charuco", "dictionary": "DICT_5X5_100", "squares_x": 8, "squares_y": 6,
           "square_length_m": 0.03, "marker_length_m": 0.022}


def test_fronto_parallel_edges_exact_pixel_centre_convention():
    # No distortion, board parallel to the image, no blur: a pixel's value is the covered fraction
    # of its area, so summing the white fraction along a row across one square edge gives the edge
    # position exactly.  A half-pixel slip of the convention would show as a 0.5 px error; the
    # principal point has odd fractions so the edges fall anywhere inside pixels.
    from pipeline.images.board import load_board
    from pipeline.sim.render import INK, PAPER
    cx, cy = 319.87, 199.29
    cam = CameraModel.from_params(600.0, 600.0, cx, cy, [0, 0, 0, 0, 0], 640, 400)
    from pipeline.sim.render import pattern_origin_m
    spec = load_board(CHESS)
    px0, py0 = pattern_origin_m(spec)  # the pattern's top-left corner in the board frame
    T = se3.T_from_rotvec([-0.09, -0.06, 0.5], [0.0, 0.0, 0.0])
    img = Renderer(cam, supersample=4).render(
        board_texture(spec, px_per_m=8000), T, np.random.default_rng(0), noise_sigma=0, light=0,
        blur_sigma_px=0, clutter=False, exposure=1.0, quantize=False)
    frac = (img - INK) / (PAPER - INK)  # 0 ink, 1 paper
    errs = []
    for k in range(1, 7):  # vertical edges at x = px0 + 0.03 k, along the middle of square row 1
        u_true = 600 * (px0 + 0.03 * k - 0.09) / 0.5 + cx
        v = int(round(600 * (py0 + 0.045 - 0.06) / 0.5 + cy))
        c = int(np.floor(u_true))
        row = frac[v, c - 10:c + 11]
        white = row.sum() if row[-1] > 0.5 else (1 - row).sum()  # paper on the right of the edge
        errs.append(c + 10.5 - white - u_true)
    for k in range(1, 5):  # horizontal edges at y = py0 + 0.03 k, down square column 1
        v_true = 600 * (py0 + 0.03 * k - 0.06) / 0.5 + cy
        u = int(round(600 * (px0 + 0.045 - 0.09) / 0.5 + cx))
        c = int(np.floor(v_true))
        col = frac[c - 10:c + 11, u]
        white = col.sum() if col[-1] > 0.5 else (1 - col).sum()
        errs.append(c + 10.5 - white - v_true)
    assert np.abs(errs).max() < 0.02  # the rest is the 4x4 supersampling's phase error


def test_distorted_tilted_views_detected_where_projected():
    from pipeline.images.board import load_board
    from pipeline.images.detect import detect_image
    cam = CameraModel.from_params(520.0, 518.0, 323.4, 197.1, [-0.12, 0.09, 0.0007, -0.0005, -0.02],
                                  640, 400)
    spec = load_board(CHARUCO)
    tex = board_texture(spec, px_per_m=5000)
    r = Renderer(cam, supersample=3)
    rng = np.random.default_rng(2)
    errs = []
    for rv in ([0.4, 0.2, 0.1], [-0.3, 0.45, 0.3], [0.1, -0.5, -0.4]):
        T = se3.T_from_rotvec([-0.12, -0.08, 0.42], rv)
        img = r.render(tex, T, rng)
        d = detect_image(img, spec)
        assert d.ok and d.count >= 20
        errs.append(d.corners_px - project_board_points(cam, T, d.object_points_m))
    e = np.concatenate(errs)
    assert np.sqrt(np.mean(np.sum(e ** 2, axis=1))) < 0.15
    assert np.abs(e.mean(axis=0)).max() < 0.05  # no systematic shift


def test_all_board_types_render_and_detect():
    from pipeline.images.board import load_board
    from pipeline.images.detect import detect_image
    cam = CameraModel.from_params(600.0, 600.0, 320.0, 200.0, [-0.05, 0.02, 0, 0, 0], 640, 400)
    r = Renderer(cam, supersample=2)
    rng = np.random.default_rng(4)
    T = se3.T_from_rotvec([-0.1, -0.07, 0.45], [0.25, -0.2, 0.05])
    boards = [CHESS, CHARUCO,
              {"type": "aruco-grid", "dictionary": "DICT_4X4_50", "squares_x": 4, "squares_y": 3,
               "marker_length_m": 0.04, "marker_separation_m": 0.01},
              {"type": "aruco", "dictionary": "DICT_4X4_50", "marker_id": 7, "marker_length_m": 0.1}]
    for b in boards:
        spec = load_board(b)
        img = r.render(board_texture(spec, px_per_m=4000), T, rng)
        d = detect_image(img, spec)
        assert d.ok, (b["type"], d.reason)
        err = d.corners_px - project_board_points(cam, T, d.object_points_m)
        # Marker corners (no sub-pixel refinement in the detector) are coarser than chessboard ones.
        assert np.abs(err).max() < (0.5 if b["type"] in ("chessboard", "charuco") else 1.5), b["type"]


def test_seeded_and_deterministic():
    cam = CameraModel.from_params(300.0, 300.0, 160.0, 100.0, [-0.1, 0, 0, 0, 0], 320, 200)
    tex = board_texture(CHARUCO, px_per_m=2000)
    r = Renderer(cam, supersample=2)
    T = se3.T_from_rotvec([-0.12, -0.09, 0.5], [0.2, 0.1, 0.0])
    a = r.render(tex, T, np.random.default_rng(9))
    b = r.render(tex, T, np.random.default_rng(9))
    c = r.render(tex, T, np.random.default_rng(10))
    assert a.dtype == np.uint8 and a.shape == (200, 320)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_board_behind_camera_is_not_drawn():
    cam = CameraModel.from_params(300.0, 300.0, 160.0, 100.0, [0, 0, 0, 0, 0], 320, 200)
    r = Renderer(cam, supersample=1)
    tex = board_texture(CHARUCO, px_per_m=2000)
    bg = np.full((200, 320), 0.5, np.float32)
    T = se3.T_from_rotvec([-0.12, -0.09, -0.5], [0.0, 0.0, 0.0])  # board 0.5 m behind
    img = r.render(tex, T, np.random.default_rng(0), noise_sigma=0, light=0, blur_sigma_px=0,
                   background=bg, exposure=200.0)
    assert np.all(img == 100)
    X, Y, front, _ = r.board_coordinates(T)
    assert not front.any()


def test_texture_scale_and_levels():
    tex = board_texture(CHARUCO, px_per_m=3000)
    img, ppm = tex.levels[0]
    assert ppm * 0.03 == pytest.approx(round(ppm * 0.03))  # whole texels per square
    assert tex.x0_m == pytest.approx(-0.015, abs=1 / ppm)   # half-square white margin
    assert img.min() == pytest.approx(0.07) and img.max() == pytest.approx(0.90)
    assert [p for _, p in tex.levels] == pytest.approx([ppm, ppm / 2, ppm / 4, ppm / 8])
    with pytest.raises(ValueError):
        BoardTexture((), 0.0, 0.0, (1.0, 1.0))
