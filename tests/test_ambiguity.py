"""Per-view ambiguities of symmetric targets resolved from the robot motion: synthetic candidate
sets against their truth (pipeline.associate.ambiguity), then rendered chessboard and single-marker
sets through `handeye calibrate`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from fixtures.scenes import make_scene
from pipeline.associate.ambiguity import (Candidates, describe, normalise_turns, report,
                                          resolve_by_chain, resolve_by_invariants)
from pipeline.core import se3
from pipeline.core.setup import Setup

CHESS = {"type": "chessboard", "squares_x": 9, "squares_y": 7, "square_length_m": 0.03}
SQUARE = {"type": "chessboard", "squares_x": 8, "squares_y": 8, "square_length_m": 0.03}
TAG = {"type": "aruco", "dictionary": "DICT_APRILTAG_36h11", "marker_length_m": 0.08, "marker_id": 0}


def _turns(board):
    from pipeline.images.board import load_board
    from pipeline.images.board_pose import board_symmetries

    return board_symmetries(load_board(board))


def _scene_with_candidates(board, n, seed, setup, flipped_fraction, noise=(0.2, 1.0)):
    """A scene whose views carry every turned labelling as candidates, the image rule's guess
    (candidate 0) being a wrong turn for a random `flipped_fraction` of them.  Returns (scene,
    Candidates, true label of each view)."""
    sc = make_scene(n, seed, setup, roll_deg=180.0, camera_noise_deg=noise[0],
                    camera_noise_mm=noise[1], robot_noise_deg=0.05, robot_noise_mm=0.2)
    sym = [(0, np.eye(4))] + _turns(board)
    rng = np.random.default_rng(seed)
    guess = np.zeros(n, int)
    wrong = rng.choice(n, int(round(flipped_fraction * n)), replace=False)
    guess[wrong] = rng.integers(1, len(sym), len(wrong))
    cands, truth = [], np.zeros(n, int)
    for i in range(n):
        # What the image rule saw: the true pose turned by its wrong guess (inverse symmetry).
        T0 = sc.T_cam_board[i] @ np.linalg.inv(sym[guess[i]][1])
        cands.append(tuple({"T_cam_board": T0 @ S, "turn_deg": t, "second_pnp": False,
                            "rms_px": 0.1} for t, S in sym))
        truth[i] = guess[i]
    return sc, Candidates.of([c[0]["T_cam_board"] for c in cands], cands), truth


def _agree_up_to_a_turn(cands, labels, truth):
    """The labels equal the truth up to one turn of every view's labelling (an equivalent
    chain); the normalised form keeps the most image-rule views."""
    return np.array_equal(normalise_turns(cands, labels), normalise_turns(cands, truth))


@pytest.mark.parametrize("board", [CHESS, SQUARE])
@pytest.mark.parametrize("setup", ["eye-in-hand", "eye-to-hand"])
def test_turned_labellings_are_resolved_by_motion_invariants_and_chain(board, setup):
    sc, cands, truth = _scene_with_candidates(board, 16, 3, setup, 0.4)
    first = resolve_by_invariants(sc.T_base_tcp, cands)
    assert first.stage == "motion invariants"
    assert _agree_up_to_a_turn(cands, first.labels, truth)
    res = resolve_by_chain(sc.T_base_tcp, cands, setup, first.labels)
    assert res.stage == "chain" and _agree_up_to_a_turn(cands, res.labels, truth)
    # From the image rule's guess alone, the chain gets there too.
    assert _agree_up_to_a_turn(cands, resolve_by_chain(sc.T_base_tcp, cands, setup).labels, truth)
    doc = report(res, [f"v{i}" for i in range(16)], cands, first)
    assert len(doc["relabelled"]) == int(np.sum(res.labels != 0)) > 0
    assert all(v["cost_ratio"] > 3 for v in doc["relabelled"])
    assert "views re-chosen from the robot motion" in describe(doc)


def test_invariants_need_no_setup_nor_direction_nor_units():
    """Stage 1 reads the robot file as it comes: inverted poses in mm give the same labels."""
    sc, cands, truth = _scene_with_candidates(CHESS, 14, 5, "eye-in-hand", 0.3)
    T = se3.inv(sc.T_base_tcp)
    T[:, :3, 3] *= 1000.0
    res = resolve_by_invariants(T, cands)
    assert _agree_up_to_a_turn(cands, res.labels, truth)


def test_robust_to_mispaired_views():
    """A quarter of the views paired with a wrong robot pose: the others still resolve right."""
    sc, cands, truth = _scene_with_candidates(CHESS, 20, 7, "eye-in-hand", 0.4)
    T = sc.T_base_tcp.copy()
    bad = np.array([2, 5, 11, 17, 19])
    T[bad] = T[np.roll(bad, 1)]
    good = np.setdiff1d(np.arange(20), bad)
    for res in (resolve_by_invariants(T, cands),
                resolve_by_chain(T, cands, "eye-in-hand", resolve_by_invariants(T, cands).labels)):
        lab = normalise_turns(cands, res.labels)
        ref = normalise_turns(cands, truth)
        agree = lab[good] == ref[good]
        # One global turn may separate them; compare up to it on the good views.
        assert agree.all() or (~agree).all()


def test_misread_robot_file_changes_nothing():
    """Angles that mean nothing (rotation vectors read as Euler degrees): stage 1 keeps the image
    rule's labels instead of inventing a labelling."""
    sc, cands, _ = _scene_with_candidates(CHESS, 12, 9, "eye-in-hand", 0.3)
    rv = se3.rotvec_from_T(sc.T_base_tcp)
    garbage = se3.T_from_euler_deg(sc.T_base_tcp[:, :3, 3], np.degrees(rv) * 7.0, "zyx")
    res = resolve_by_invariants(garbage, cands)
    assert res.stage == "none" and not len(res.changed())


def test_second_pnp_solution_chosen_only_where_the_chain_says_so():
    """Planar two-fold ambiguity: candidate 1 a pose tilted 15-30 deg away.  Where it is the true
    one the chain picks it, elsewhere the best-reprojection pose stays."""
    sc = make_scene(14, 11, "eye-to-hand", camera_noise_deg=0.1, camera_noise_mm=0.5)
    rng = np.random.default_rng(11)
    swapped = np.zeros(14, bool)
    swapped[[1, 6, 9]] = True
    cands = []
    for i in range(14):
        flip = sc.T_cam_board[i] @ se3.T_from_rotvec([0, 0, 0], [rng.uniform(0.25, 0.5), 0, 0])
        first, second = (flip, sc.T_cam_board[i]) if swapped[i] else (sc.T_cam_board[i], flip)
        cands.append(({"T_cam_board": first, "rms_px": 0.2},
                      {"T_cam_board": second, "second_pnp": True, "rms_px": 0.3}))
    c = Candidates.of([x[0]["T_cam_board"] for x in cands], cands)
    res = resolve_by_chain(sc.T_base_tcp, c, "eye-to-hand",
                           resolve_by_invariants(sc.T_base_tcp, c).labels)
    assert np.array_equal(res.labels == 1, swapped)
    doc = report(res, [f"v{i}" for i in range(14)], c)
    assert [v["name"] for v in doc["relabelled"]] == ["v1", "v6", "v9"]
    assert all(v["second_pnp"] and v["chosen"] == "second PnP solution" for v in doc["relabelled"])


def test_no_candidates_no_change():
    sc = make_scene(8, 1)
    c = Candidates.of(sc.T_cam_board, [None] * 8)
    assert resolve_by_invariants(sc.T_base_tcp, c).stage == "none"
    assert resolve_by_chain(sc.T_base_tcp, c, Setup.EYE_IN_HAND).stage == "none"


# ----------------------------------------------------------------------- rendered sets, the CLI

def rendered_set(out: Path, seed: int, setup: str, board: dict, n: int, roll_deg: float,
                 stated: bool = True, **views) -> Path:
    """A rendered set (pipeline.sim) whose camera rolls up to +-`roll_deg` about its optical axis
    between views; returns its config.yaml (setup stated or left to the data)."""
    import cv2

    from pipeline.images.board import board_to_dict, load_board
    from pipeline.images.camera import write_camera
    from pipeline.sim.simulate import (_ground_truth_doc, default_camera, pose_csv_text,
                                       render_views, simulate_poses)

    (out / "images").mkdir(parents=True, exist_ok=True)
    spec, cam = load_board(board), default_camera()
    pose_rng, _, image_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
    truth = simulate_poses(seed, setup, n, spec, cam, rng=pose_rng, roll_deg=roll_deg,
                           max_tries=20000, **views)
    (out / "board.yaml").write_text(yaml.safe_dump(board_to_dict(spec)))
    write_camera(out / "camera.yaml", cam)
    (out / "robot.csv").write_text(pose_csv_text(truth.names, truth.T_base_tcp))
    gt = _ground_truth_doc(truth, cam, board_to_dict(spec), (0, 0), (0, 0), True)
    (out / "ground_truth.yaml").write_text(yaml.safe_dump(gt))
    for name, img in zip(truth.names, render_views(truth.T_cam_board, spec, cam, image_rng,
                                                   supersample=2)):
        cv2.imwrite(str(out / "images" / name), img)
    cfg = {"images": "images/", "board": "board.yaml", "camera": "camera.yaml",
           "robot_poses": {"path": "robot.csv", "units": "m", "rotation": "rotvec",
                           "inverted": False},
           "pair_by": "name", "ground_truth": "ground_truth.yaml", "bootstrap": {"count": 0}}
    if stated:
        cfg["setup"] = setup
    (out / "config.yaml").write_text(yaml.safe_dump(cfg))
    return out / "config.yaml"


def _calibrate(cfg: Path, capsys):
    from cli.main import main
    from pipeline.output.result import load_result

    code = main(["calibrate", str(cfg), "-o", str(cfg.parent / "out"), "--no-report"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    res = load_result(cfg.parent / "out" / "handeye.yaml")
    X = np.asarray(yaml.safe_load((cfg.parent / "ground_truth.yaml").read_text())["matrix"])
    return res, printed, float(se3.rotation_error_deg(X, res.X)), \
        float(se3.translation_error_mm(X, res.X))


@pytest.mark.slow
@pytest.mark.parametrize("board, setup, roll, seed, stated", [
    (CHESS, "eye-in-hand", 100.0, 6, False),     # rolls past 90 deg; setup from the data
    (SQUARE, "eye-in-hand", 180.0, 3, True),     # past 180 deg; square grid: four labellings
    (CHESS, "eye-to-hand", 180.0, 2, False),     # past 180 deg; the setup vote sees consistent views
])
def test_rendered_rolling_chessboard_solves_and_lists_the_relabelled_views(
        tmp_path, capsys, board, setup, roll, seed, stated):
    cfg = rendered_set(tmp_path, seed, setup, board, 10, roll, stated)
    res, printed, rot, trans = _calibrate(cfg, capsys)
    assert res.raw["setup"] == setup
    assert rot < 0.1 and trans < 1.0
    views = res.raw["view_ambiguities"]
    assert views["relabelled"] and all(v["turn_deg"] in (90, 180, 270) and v["cost_ratio"] > 100
                                       for v in views["relabelled"])
    assert "views re-chosen from the robot motion" in printed
    for v in views["relabelled"]:
        assert v["name"] in printed or "more" in printed
    # The relabelled views' corners reproject through the chain (their labels were turned too).
    assert res.raw["residuals"]["reprojection_px"]["rms"] < 1.0


@pytest.mark.slow
def test_rendered_single_marker_eye_to_hand_solves(tmp_path, capsys):
    """One AprilTag on the flange, the setup from the data: within 0.1 deg / 1 mm; the second
    PnP solutions are offered and none beats the first here (no view listed)."""
    cfg = rendered_set(tmp_path, 8, "eye-to-hand", TAG, 12, 180.0, stated=False)
    res, _, rot, trans = _calibrate(cfg, capsys)
    assert res.raw["setup"] == "eye-to-hand"
    assert rot < 0.1 and trans < 1.0
    assert res.raw.get("view_ambiguities", {}).get("relabelled", []) == []


def _same_up_to_a_turn(cands, labels, truth, views):
    d = (cands.turn_deg[views, labels[views]] - cands.turn_deg[views, truth[views]]) % 360
    return bool(np.all(d == d[0]))


@pytest.mark.parametrize("board", [CHESS, SQUARE])
@pytest.mark.parametrize("setup", ["eye-in-hand", "eye-to-hand"])
def test_sweep_flips_noise_and_mispaired_views(board, setup):
    """Up to 60 % of the views on a wrong labelling, 1 deg / 5 mm camera noise, a fifth of the
    views paired with another view's robot pose: every correctly paired view ends right."""
    for n in (6, 10, 30):
        for seed in range(3):
            sc, cands, truth = _scene_with_candidates(board, n, seed, setup, 0.6, noise=(1.0, 5.0))
            T = sc.T_base_tcp.copy()
            bad = np.random.default_rng(seed + 99).choice(n, n // 5, replace=False)
            if len(bad) > 1:
                T[bad] = T[np.roll(bad, 1)]
            good = np.setdiff1d(np.arange(n), bad)
            first = resolve_by_invariants(T, cands)
            assert _same_up_to_a_turn(cands, first.labels, truth, good), (n, seed)
            res = resolve_by_chain(T, cands, setup, first.labels)
            assert _same_up_to_a_turn(cands, res.labels, truth, good), (n, seed)


@pytest.mark.slow
def test_rendered_small_tag_far_away_re_chooses_the_flipped_views():
    """A 5 cm AprilTag 0.8-1.2 m away, nearly face-on: IPPE's two solutions fit within noise and
    the first is tens of degrees off in some views.  The chain re-chooses exactly those whose
    second solution is far nearer the truth, and none whose second solution is farther."""
    from pipeline.images.board import load_board
    from pipeline.images.board_pose import estimate_board_pose
    from pipeline.images.detect import detect_image
    from pipeline.sim.simulate import default_camera, render_views, simulate_poses

    tag = {**TAG, "marker_length_m": 0.05}
    spec, cam = load_board(tag), default_camera()
    pose_rng, _, image_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(11).spawn(3))
    truth = simulate_poses(11, "eye-to-hand", 12, spec, cam, rng=pose_rng, roll_deg=35.0,
                           distance_m=(0.8, 1.2), tilt_deg=(0.0, 25.0), max_tries=20000)
    poses = [estimate_board_pose(detect_image(img, spec), cam, board=spec)
             for img in render_views(truth.T_cam_board, spec, cam, image_rng, supersample=2)]
    assert all(p.ok for p in poses)
    cands = Candidates.of([p.T_cam_board for p in poses], [p.candidates for p in poses])
    err = np.array([[se3.rotation_error_deg(truth.T_cam_board[i], cands.T_cam_board[i, k]) for k in (0, 1)]
                    for i in range(12)])
    assert cands.second[:, 1].sum() >= 6                  # most views offer the second solution
    first = resolve_by_invariants(truth.T_base_tcp, cands)
    res = resolve_by_chain(truth.T_base_tcp, cands, "eye-to-hand", first.labels)
    chosen = set(res.changed().tolist())
    flipped = set(np.flatnonzero(err[:, 0] > err[:, 1] + 10.0).tolist())
    assert flipped and flipped <= chosen
    assert all(err[i, 1] < err[i, 0] for i in chosen)
