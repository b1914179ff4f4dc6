"""report.html: self-contained, every section present, rebuilt from the result file alone."""

from __future__ import annotations

import base64
import re
import shutil
import subprocess

import numpy as np
import pytest

from pipeline.core import se3
from pipeline.solve.motions import solve_poses
from pipeline.output.report import build_report, write_report
from pipeline.output.result import write_result
from fixtures.scenes import make_scene

SECTIONS = ("summary", "solvers", "residuals", "uncertainty", "poses", "images", "intrinsics", "time",
            "inputs")


def _synthetic(seed=0, n=8, setup="eye-in-hand"):
    s = make_scene(n=n, seed=seed, setup=setup, camera_noise_deg=0.01, camera_noise_mm=0.5)
    return s.T_base_tcp, s.T_cam_board, s.X


def _result(tmp_path, with_images_dir=False, samples=None, dropped_reason="blurred: sharpness 3.1 < 10"):
    T_bt, T_cb, X_true = _synthetic()
    sol = solve_poses(T_bt, T_cb, setup="eye-in-hand", method="kronecker", others=True)
    rng = np.random.default_rng(1)
    rows = []
    for i in range(len(T_bt)):
        corners = rng.uniform([50, 50], [590, 430], (30, 2))
        rows.append({"image": f"img_{i:03d}.png", "used": True, "reason": None, "rms_px": 0.2,
                     "chain_rms_px": 0.5 + 0.1 * i, "board_trans_mm": 0.3, "T_base_tcp": T_bt[i],
                     "T_cam_board": T_cb[i], "t_s": None, "image_size": [640, 480],
                     "corners_px": corners, "detected": True})
    rows.append({"image": "img_blurred.png", "used": False, "reason": dropped_reason,
                 "image_size": [640, 480], "detected": False})
    rd = {"images": rows, "images_dir": None if not with_images_dir else
          {"absolute": str(tmp_path / "gone"), "relative_to_result": "gone"},
          "residual_rot_deg": sol.residual_rot_deg, "residual_trans_mm": sol.residual_trans_mm,
          "bootstrap_rotation_deg": np.abs(rng.normal(0, 0.01, 50)),
          "bootstrap_translation_mm": np.abs(rng.normal(0, 0.5, 50))}
    intr = {"K": [[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]], "dist": [0.01, 0, 0, 0, 0], "fx": 600.0,
            "fy": 600.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480, "model": "radtan5",
            "rms_px": 0.21, "per_view_rms_px": {r["image"]: 0.2 for r in rows[:-1]}, "coverage": 0.6,
            "rejected": {"img_blurred.png": "detection failed: blurred"}}
    path = write_result(
        tmp_path / "handeye.yaml", sol,
        uncertainty={"rotation_deg": 0.03, "translation_mm": 0.8, "method": "bootstrap", "count": 50},
        verdict={"level": "usable", "reasons": ["uncertainty 0.03 deg, 0.8 mm: 4 mm at 0.5 m"],
                 "checks": [{"check": "uncertainty", "level": "usable", "text": "4 mm at 0.5 m"}]},
        samples=samples or {"used": [r["image"] for r in rows[:-1]], "count_used": 8, "count_dropped": 1,
                            "dropped": [{"image": "img_blurred.png", "reason": "blurred"}],
                            "reasons": {"blurred": 1}},
        intrinsics=intr, inputs={"robot_poses": {"path": "robot.csv", "sha256": "ab" * 32}},
        ground_truth={"kind": "ground truth", "path": "gt.yaml", "matrix": X_true,
                      "rotation_deg": float(se3.rotation_error_deg(X_true, sol.X)),
                      "translation_mm": float(se3.translation_error_mm(X_true, sol.X))},
        refinement={"what": "reprojection refinement", "matrix": sol.X, "rms_before_px": 0.6,
                    "rms_after_px": 0.4, "rotation_deg_from_chosen": 0.0, "translation_mm_from_chosen": 0.0},
        pairing={"by": "name", "source": "name: file stems"}, report_data=rd)
    return path, sol


def _data_images(text):
    return re.findall(r'src="data:image/(png|jpeg);base64,([A-Za-z0-9+/=]+)"', text)


def test_report_has_sections_and_embedded_images(tmp_path):
    path, sol = _result(tmp_path)
    out = write_report(path)
    assert out == tmp_path / "report.html"
    text = out.read_text()
    for s in SECTIONS:
        assert f"id='{s}'" in text, s
    imgs = _data_images(text)
    # plots (residuals, bars, bootstrap, 3D, coverage, per-view) + 9 thumbnails
    assert len(imgs) >= 15
    for kind, b64 in imgs:
        raw = base64.b64decode(b64)
        assert raw[:4] == b"\x89PNG" if kind == "png" else raw[:2] == b"\xff\xd8"
    # Self-contained: nothing fetched from elsewhere.
    assert not re.search(r'(src|href)="(http|//|file:)', text)
    assert "USABLE" in text and "4 mm at 0.5 m" in text
    assert "blurred: sharpness 3.1" in text
    assert "kronecker" in text and "tsai" in text
    assert sol.name in text and "p[" in text
    assert "reprojection refinement" in text


def test_report_reads_reason_codes(tmp_path):
    """The result's reasons in their coded forms: samples.dropped as {name, code, detail} (the
    counts by code derived from it when the result gives none), an image row's reason as the
    display string "code: detail", and a {code, detail} mapping shown the same way."""
    names = [f"img_{i:03d}.png" for i in range(8)]
    dropped = [{"name": "img_blurred.png", "code": "blurred",
                "detail": "blurred (variance of Laplacian 0.0 below 20): no board"}]
    path, _ = _result(tmp_path, samples={"used": names, "dropped": dropped},
                      dropped_reason="blurred: blurred (variance of Laplacian 0.0 below 20): no board")
    text = build_report(path)
    assert "8 used, 1 dropped: blurred 1." in text
    assert "dropped: blurred: blurred (variance of Laplacian 0.0 below 20): no board" in text

    path, _ = _result(tmp_path / "m", samples={"used": names, "count_used": 8, "count_dropped": 1,
                                               "dropped": dropped, "reasons": {"blurred": 1}},
                      dropped_reason={"code": "blurred", "detail": "variance 0.0"})
    text = build_report(path)
    assert "8 used, 1 dropped: blurred 1." in text and "dropped: blurred: variance 0.0" in text


def test_report_rebuilt_by_cli_from_result_alone(tmp_path):
    from cli.main import main

    path, _ = _result(tmp_path, with_images_dir=True)
    target = tmp_path / "elsewhere" / "r.html"
    assert main(["report", str(path), "-o", str(target)]) == 0
    text = target.read_text()
    assert "not beside the result any more" in text
    assert len(_data_images(text)) >= 15
    # Deterministic apart from nothing time-dependent: same result, same report.
    assert build_report(path) == text


def test_report_on_bad_result_is_one_line_error(tmp_path, capsys):
    from cli.main import main

    bad = tmp_path / "x.yaml"
    bad.write_text("schema: 1\n")
    assert main(["report", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "x.yaml" in err


def _browser():
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable",
                 "chrome-headless-shell", "chromium-headless-shell"):
        p = shutil.which(name)
        if p:
            return p
    return None


def test_report_renders_in_headless_browser(tmp_path):
    exe = _browser()
    if exe is None:
        pytest.skip("no chromium/chrome on PATH: headless rendering not checked here")
    path, _ = _result(tmp_path)
    out = write_report(path)
    dom = subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom",
                          out.as_uri()], capture_output=True, text=True, timeout=600)
    assert dom.returncode == 0, dom.stderr[-500:]
    assert "Solver consensus" in dom.stdout and dom.stdout.count("<img") >= 15
    shot = tmp_path / "shot.png"
    r = subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu",
                        f"--screenshot={shot}", "--window-size=1200,3000", out.as_uri()],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and shot.stat().st_size > 10_000


def test_report_of_a_bare_result(tmp_path):
    """A result with no report data (e.g. from `handeye solve`) still gives a complete page."""
    T_bt, T_cb, _ = _synthetic(seed=2)
    sol = solve_poses(T_bt, T_cb, setup="eye-in-hand", method="park", others=False)
    path = write_result(tmp_path / "h.yaml", sol)
    text = write_report(path).read_text()
    for s in SECTIONS:
        assert f"id='{s}'" in text, s
    assert "park" in text and "No images" in text
