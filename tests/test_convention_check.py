"""Convention check: seeded synthetic hand-eye data written under wrong or unstated conventions; the
check must find the one under which the data are consistent, refuse ties, and warn when an explicit
option is contradicted."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fixtures.scenes import make_scene
from pipeline.core import se3
from pipeline.poses.conventions import camera_direction_prior, check_conventions, check_series
from pipeline.core.errors import InputError
from pipeline.core.setup import Setup
from pipeline.associate.pairing import pair
from pipeline.poses.readers import read_poses

from fixtures.datasets import need_dataset


def scene(n=20, seed=0, setup="eye-in-hand", noise_deg=0.05, noise_m=0.0003):
    """Ground truth (fixtures.scenes): X, T_base_tcp (n), T_cam_board (n) with the board 0.3-0.6 m
    in front of the camera; per-axis board-pose noise noise_deg, noise_m."""
    s = make_scene(n, seed, setup, camera_noise_deg=noise_deg, camera_noise_mm=noise_m * 1e3)
    return s.X, s.T_base_tcp, s.T_cam_board


def write_csv(path, T, units="m", rotation="rotvec", names=True):
    f = 1000.0 if units == "mm" else 1.0
    if rotation == "rotvec":
        head, rot = "rx,ry,rz", se3.rotvec_from_T(T)
    elif rotation.startswith("euler"):
        order = rotation.split("-")[1]
        head = "roll,pitch,yaw"
        rot = Rotation.from_matrix(T[:, :3, :3]).as_euler(order, degrees=True)
    elif rotation == "quat-wxyz7":
        lines = [" ".join(f"{v:.12g}" for v in [*(f * T[i, :3, 3]), *se3.quat_wxyz_from_T(T[i])])
                 for i in range(len(T))]
        Path(path).write_text("\n".join(lines))
        return path
    lines = [("image," if names else "") + "x,y,z," + head]
    for i in range(len(T)):
        lines.append((f"img{i:02d}," if names else "") + ",".join(
            f"{v:.12g}" for v in [*(f * T[i, :3, 3]), *rot[i]]))
    Path(path).write_text("\n".join(lines))
    return path


def run(tmp_path, T_r, T_c, setup=None, robot_kw=None, camera_kw=None, explicit=None, **wr):
    rp = write_csv(tmp_path / "robot.csv", T_r, **wr.get("robot", {}))
    cp = write_csv(tmp_path / "camera.csv", T_c, **wr.get("camera", {}))
    r = read_poses(rp, "robot", **(robot_kw or {}))
    c = read_poses(cp, "camera", **(camera_kw or {}))
    return check_series(r, c, pair(r, c), setup=setup, explicit={**(robot_kw or {}),
                                                                 **(explicit or {})})


def assert_X(rep, X, setup, tol_deg=0.3, tol_mm=3.0):
    from pipeline.solve.axxb import solve_axxb
    P = rep.T_base_tcp if setup == "eye-in-hand" else se3.inv(rep.T_base_tcp)
    i, j = np.triu_indices(len(P), 1)
    A, B = se3.inv(P[i]) @ P[j], rep.T_cam_board[i] @ se3.inv(rep.T_cam_board[j])
    Xe = solve_axxb(A, B, method="kronecker-2step").X
    assert se3.rotation_error_deg(X, Xe) < tol_deg
    assert se3.translation_error_mm(X, Xe) < tol_mm


def test_plain_files_are_confirmed(tmp_path):
    X, T, C = scene()
    rep = run(tmp_path, T, C, setup="eye-in-hand")
    assert (rep.setup, rep.robot_inverted, rep.camera_inverted) == ("eye-in-hand", False, False)
    assert rep.robot_units == rep.camera_units == "m" and rep.robot_rotation == "rotvec"
    assert rep.margin_rotation > 10 and not rep.warnings
    assert_X(rep, X, "eye-in-hand")


def test_inverted_robot_mm_found(tmp_path):
    X, T, C = scene(seed=1)
    rep = run(tmp_path, se3.inv(T), C, setup="eye-in-hand", robot={"units": "mm"})
    assert rep.robot_inverted and rep.robot_units == "mm" and rep.camera_units == "m"
    assert any("T_tcp_base" in n for n in rep.notes)
    assert_X(rep, X, "eye-in-hand")


def test_setup_inferred_from_data(tmp_path):
    X, T, C = scene(seed=2, setup="eye-to-hand")
    rep = run(tmp_path, T, C)
    assert rep.setup == "eye-to-hand" and not rep.robot_inverted
    assert rep.setup_source.startswith("data")
    assert_X(rep, X, "eye-to-hand")


def test_rotation_form_found_for_unstated_euler_order(tmp_path):
    X, T, C = scene(seed=3)
    # intrinsic XYZ in degrees: not the reader's default (extrinsic xyz)
    rep = run(tmp_path, T, C, setup="eye-in-hand", robot={"rotation": "euler-XYZ-deg"})
    assert rep.robot_rotation == "euler-XYZ-deg"
    assert any("euler-XYZ-deg" in n for n in rep.notes)
    assert_X(rep, X, "eye-in-hand")


def test_quaternion_order_found_for_headerless_rows(tmp_path):
    X, T, C = scene(seed=4)
    rep = run(tmp_path, T, C, setup="eye-in-hand", robot={"rotation": "quat-wxyz7"})
    assert rep.robot_rotation == "quat-wxyz"
    assert_X(rep, X, "eye-in-hand")


def test_inverted_camera_file_found_by_cheirality(tmp_path):
    X, T, C = scene(seed=5)
    assert camera_direction_prior(C) == (False, camera_direction_prior(C)[1])
    rep = run(tmp_path, T, se3.inv(C), setup="eye-in-hand")
    assert rep.camera_inverted and not rep.robot_inverted
    assert_X(rep, X, "eye-in-hand")


def test_units_ratio_overrides_a_weak_magnitude_guess():
    X, T, C = scene(seed=6)
    T_mm_read_as_m = T.copy()
    T_mm_read_as_m[:, :3, 3] *= 1000.0       # a mm file the magnitudes wrongly called metres
    rep = check_conventions({"rotvec": T_mm_read_as_m}, {"rotvec": C}, setup="eye-in-hand",
                            robot_units_read="m", robot_units=["m", "mm"], camera_units=["m"],
                            units_prior={"robot": "m"})
    assert rep.robot_units == "mm" and rep.camera_units == "m"
    assert any("robot units read as mm" in n for n in rep.notes)
    assert np.allclose(rep.T_base_tcp, T)


def test_explicit_option_contradicted_warns_with_figures(tmp_path):
    X, T, C = scene(seed=7)
    rep = run(tmp_path, T, C, setup="eye-in-hand", robot_kw={"inverted": True})
    assert rep.robot_inverted            # the option is obeyed ...
    assert rep.warnings and "contradicted" in rep.warnings[0] and "deg" in rep.warnings[0]


def test_explicit_units_contradicted_warns(tmp_path):
    X, T, C = scene(seed=8)
    rep = run(tmp_path, T, C, setup="eye-in-hand", robot_kw={"units": "mm"})
    assert rep.robot_units == "mm" and any("units" in w for w in rep.warnings)


def test_two_equal_fits_are_refused():
    X, T, C = scene(seed=9)
    with pytest.raises(InputError, match="ambiguous"):
        check_conventions({"euler-xyz-deg": T, "euler-XYZ-deg": T.copy()}, {"rotvec": C},
                          setup="eye-in-hand", robot_units=["m"], camera_units=["m"])


def test_equal_unit_ratios_keep_the_read_units():
    X, T, C = scene(seed=10)
    # Both files' units free and no prior: (m, m) and (mm, mm) score the same (the check is
    # scale-free), so the units as read are kept.
    rep = check_conventions({"rotvec": T}, {"rotvec": C}, setup="eye-in-hand",
                            robot_units=["m", "mm"], camera_units=["m", "mm"])
    assert (rep.robot_units, rep.camera_units) == ("m", "m")


def test_with_a_stand_in_solver():
    """The pure core accepts any solver(A, B, method) -> X (used before pipeline.solve existed)."""
    X, T, C = scene(seed=11, noise_deg=0.0, noise_m=0.0)
    seen = []

    def oracle(A, B, method):
        seen.append(len(A))
        return X

    rep = check_conventions({"matrix": T}, {"matrix": C}, setup="eye-in-hand", solver=oracle)
    assert seen and not rep.robot_inverted
    best = [r for r in rep.candidates if r.as_dict()["class"] == "chosen"]
    assert min(r.cost for r in best) < 1e-6


# ---------------------------------------------------------------------------------- datasets

def test_moveit_eye_to_hand_conventions():
    p = need_dataset("moveit-calibration", "pose_samples.json")
    r, c = read_poses(p, "robot"), read_poses(p, "camera")
    rep = check_series(r, c, pair(r, c))
    assert rep.setup == "eye-to-hand" and not rep.robot_inverted and not rep.camera_inverted
    assert rep.margin_rotation > 50


def test_doosan_conventions_mm_robot_m_board():
    folder = need_dataset("doosan-charuco", "data", "poses")
    r, c = read_poses(folder, "robot"), read_poses(folder, "camera")
    rep = check_series(r, c, pair(r, c), setup="eye-in-hand")
    assert (rep.robot_units, rep.camera_units) == ("mm", "m")
    assert not rep.robot_inverted and not rep.camera_inverted
    assert rep.margin_units > 100


def test_tabb_robot_file_found_inverted_and_mm():
    """Only the robot file ships; the check needs camera poses, which the tabb test of
    tests/test_solve_cli.py computes from the images.  Here: the robot file alone against camera
    poses synthesised from Tabb's published X and Z (world<-base, camera<-gripper)."""
    p = need_dataset("tabb-usda-ds1", "datasets", "1", "robot_cali.txt")
    r = read_poses(p, "robot")                         # read as if it held T_base_tcp
    T_tcp_base = r.T_base_tcp                          # it really holds gripper<-base
    Xw = np.array([[0.00471733, 0.00619057, 0.99997, -382.141e-3],
                   [-0.038563, 0.999238, -0.00600412, 44.7342e-3],
                   [-0.999245, -0.0385335, 0.00495246, -2201.57e-3], [0, 0, 0, 1]])
    Z = np.array([[0.997365, -0.0725279, 0.00171889, 8.98549e-3],
                  [0.072544, 0.997283, -0.0128158, 29.718e-3],
                  [-0.000784715, 0.0129068, 0.999916, -2.96242e-3], [0, 0, 0, 1]])
    Xw, Z = se3.check_transform(Xw), se3.check_transform(Z)
    # T_cam_board = Z @ T_tcp_base @ inv(world<-base) ... the board is the world: board<-base = Xw
    C = Z @ T_tcp_base @ se3.inv(Xw)
    rep = check_conventions({"matrix": T_tcp_base}, {"matrix": C}, setup="eye-in-hand",
                            robot_units_read="mm", camera_units_read="m",
                            robot_units=["m", "mm"], camera_units=["m", "mm"],
                            units_prior={"robot": "mm", "camera": "m"})
    # read_poses gave inv(file) as "T_base_tcp" is what we passed as the file direction, so the
    # data must ask for the inverse of that: the file itself
    assert rep.robot_inverted and rep.robot_units == "mm"
    assert r.form.units == "mm"


def test_explicit_rotation_form_contradicted_warns(tmp_path):
    X, T, C = scene(seed=12)
    rep = run(tmp_path, T, C, setup="eye-in-hand", robot_kw={"rotation": "euler-xyz-rad"})
    assert rep.robot_rotation == "euler-xyz-rad"          # obeyed ...
    assert rep.warnings and "rotvec" in rep.warnings[0]   # ... and the better form is named


def test_degenerate_motion_is_a_solve_error_not_a_convention_guess():
    from pipeline.core.errors import SolveError
    X, T, C = scene(seed=13)
    # every robot rotation about one axis: no interpretation can be solved -> exit 3 with figures
    ang = np.linspace(0, 1.5, len(T))
    Rz = Rotation.from_rotvec(np.outer(ang, [0, 0, 1])).as_matrix()
    P = se3.make_T(Rz, T[:, :3, 3])
    Cz = se3.make_T(np.swapaxes(Rz, 1, 2), C[:, :3, 3])
    with pytest.raises(SolveError):
        check_conventions({"matrix": P}, {"matrix": Cz}, setup="eye-in-hand")


# ------------------------------------------------------------------------------------ ties

_FLIP = se3.make_T(Rotation.from_euler("x", 180, degrees=True).as_matrix(), np.zeros(3))


def _facing_scene(seed):
    """A scene whose board frame faces the camera (z towards it): the board is in front of the
    camera in both readings of the camera file, so cheirality cannot decide."""
    X, T, C = scene(seed=seed)
    C = C @ _FLIP
    assert camera_direction_prior(C)[0] is None and camera_direction_prior(se3.inv(C))[0] is None
    return X, T, C


def test_tie_takes_the_default_directions_and_says_so(tmp_path):
    X, T, C = _facing_scene(21)
    rep = run(tmp_path, T, C, setup="eye-in-hand")
    assert not rep.camera_inverted and not rep.robot_inverted
    assert rep.ties and rep.ties[0]["margin"] == pytest.approx(1.0)
    assert rep.camera_direction_source == "default (tie)"
    assert rep.margin == pytest.approx(1.0) and rep.summary()["ties"]
    line = rep.describe()
    assert "TIE (1x)" in line and "runner-up costs" not in line      # no wide margin printed
    assert_X(rep, X, "eye-in-hand")
    assert "other setup" not in rep.ties[0]["text"]      # the setup was stated


def test_a_tie_with_the_setup_open_says_the_setup_is_tied_too(tmp_path):
    X, T, C = _facing_scene(21)
    rep = run(tmp_path, T, C)
    assert rep.ties and "the other reading is the other setup" in rep.ties[0]["text"]


def test_tie_default_is_wrong_for_an_inverted_file_but_lowers_the_verdict(tmp_path):
    from pipeline.assess.verdict import judge

    X, T, C = _facing_scene(22)
    rep = run(tmp_path, T, se3.inv(C), setup="eye-in-hand")
    assert rep.ties and not rep.camera_inverted        # the data cannot tell: the default
    v = judge(conventions=rep.summary())
    assert any(c["check"] == "conventions" and c["level"] == "unreliable" for c in v.checks)
    assert "convention tie" in " ".join(v.reasons)


def test_stated_camera_direction_always_wins(tmp_path):
    X, T, C = _facing_scene(23)
    rep = run(tmp_path, T, se3.inv(C), setup="eye-in-hand", camera_kw={"inverted": True},
              explicit={"camera_inverted": True})
    assert rep.camera_inverted and not rep.ties and rep.camera_direction_source == "option"
    assert_X(rep, X, "eye-in-hand")
    # and against decisive cheirality too: obeyed, with a loud warning
    X, T, C = scene(seed=24)
    rep = run(tmp_path, T, C, setup="eye-in-hand", camera_kw={"inverted": True},
              explicit={"camera_inverted": True})
    assert rep.camera_inverted and rep.camera_direction_source == "option"


def test_cheirality_counts_only_where_decisive():
    _, _, C = scene(seed=25)
    assert camera_direction_prior(C)[0] is False
    assert camera_direction_prior(se3.inv(C))[0] is True
    part = C.copy()
    part[:6, :3, 3] *= -1.0            # a third of the boards behind the camera: not decisive
    assert camera_direction_prior(part)[0] is None


def test_chosen_label_follows_the_column_name_tie_break():
    X, T, C = scene(seed=9)
    rep = check_conventions({"euler-xyz-deg": T, "euler-XYZ-deg": T.copy()}, {"rotvec": C},
                            setup="eye-in-hand", robot_units=["m"], camera_units=["m"],
                            robot_rotation_prior="euler-XYZ-deg")
    assert rep.robot_rotation == "euler-XYZ-deg"
    chosen = {r.robot_rotation for r in rep.candidates if r.as_dict()["class"] == "chosen"}
    assert chosen == {"euler-XYZ-deg"}


def test_near_tie_of_directions_under_a_given_setup_keeps_the_defaults():
    from pipeline.poses.conventions import Candidate, _choose_interpretation, _Options, mark_chosen

    def row(e_r, c, cost):
        return Candidate("rotvec", "rotvec", e_r, c, cost=cost, cost_any_units=cost, rot_deg=0.1,
                         board_rot_deg=0.1, motion_deg=30.0, rot_rel=0.2, trans_rel_best=0.01)

    rows = [row(False, False, 1.1), row(True, True, 1.1), row(True, False, 1.0),
            row(False, True, 1.0)]
    opts = _Options(setup=Setup.EYE_IN_HAND, robot_inverted=None, camera_inverted=None,
                    robot_rotation=None, camera_rotation=None, camera_inverted_prior=None,
                    robot_rotation_prior=None, camera_rotation_prior=None, robot_units_read="m",
                    camera_units_read="m", robot_units=("m",), camera_units=("m",),
                    units_prior={}, ambiguity_ratio=1.5, contradiction_ratio=2.0)
    ties, notes, warnings = [], [], []
    best, margin = _choose_interpretation(rows, rows, {"rotvec": None}, {"rotvec": None}, opts,
                                          warnings, notes, ties)
    assert (best.robot_side_inverse, best.camera_inverted) == (False, False)
    assert ties and ties[0]["margin"] == pytest.approx(1.0 / 1.1)
    assert margin == pytest.approx(1.0 / 1.1)            # honest: below 1, not a wide margin
    rows = mark_chosen(rows, best)
    assert {r.as_dict()["class"] for r in rows
            if not r.robot_side_inverse and not r.camera_inverted} == {"chosen"}
    # without a setup the same near-tie is a setup question: refused
    opts2 = replace(opts, setup=None)
    with pytest.raises(InputError, match="ambiguous"):
        _choose_interpretation(rows, rows, {"rotvec": None}, {"rotvec": None}, opts2, [], [], [])
