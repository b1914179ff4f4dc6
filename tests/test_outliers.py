"""Gross outliers go before the conventions vote (pipeline.associate.outliers): a corrupted robot
row kilometres away and a rigid jump are dropped with the reason `gross-outlier`, the answer is the
ground truth's; clean data, in any units, direction or setup, loses nothing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from cli.main import main
from fixtures.scenes import make_scene
from pipeline.associate import outliers
from pipeline.associate.outliers import find_gross_outliers
from pipeline.core import se3

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "eye_in_hand"
TRUTH = np.array(yaml.safe_load((EXAMPLE / "ground_truth.yaml").read_text())["matrix"], float)


def _corrupt(src: Path, dst: Path, row: int, column: str, value: str, scale: float = 1.0) -> Path:
    """A copy of a CSV pose file with one field of one data row replaced (and positions scaled)."""
    lines = src.read_text().splitlines()
    head = lines[0].split(",")
    out = [lines[0]]
    for k, line in enumerate(lines[1:]):
        f = line.split(",")
        for c in ("x", "y", "z"):
            f[head.index(c)] = repr(float(f[head.index(c)]) * scale)
        if k == row:
            f[head.index(column)] = value
        out.append(",".join(f))
    dst.write_text("\n".join(out) + "\n")
    return dst


def _solve(tmp_path: Path, robot: Path, *extra) -> tuple[int, dict | None, str]:
    out = tmp_path / "r.yaml"
    code = main(["solve", "--robot-poses", str(robot), "--camera-poses",
                 str(EXAMPLE / "camera_poses.csv"), "--bootstrap", "0", *extra, "-o", str(out)])
    return code, (yaml.safe_load(out.read_text()) if out.exists() else None), ""


@pytest.mark.parametrize("units, scale, value", [("m", 1.0, "32794"), ("mm", 1000.0, "327940")])
def test_a_robot_row_kilometres_away_is_dropped_before_the_vote(tmp_path, units, scale, value):
    """The reported case: `y = 32794 m` in one row made `solve` answer exit 0 with a flipped setup
    and 174 deg error. Now the row is dropped as a gross outlier and the answer is the truth's."""
    robot = _corrupt(EXAMPLE / "robot.csv", tmp_path / "robot.csv", 5, "y", value, scale)
    code, doc, _ = _solve(tmp_path, robot)
    assert code == 0
    dropped = {d["name"]: d["code"] for d in doc["samples"]["dropped"]}
    assert dropped == {"img_005": "gross-outlier"}
    assert doc["setup"] == "eye-in-hand"
    X = np.array(doc["transform"]["matrix"], float)
    assert se3.rotation_error_deg(TRUTH, X) < 0.1
    assert se3.translation_error_mm(TRUTH, X) < 1.0
    assert doc["conventions"]["robot"]["units"] == units


def test_a_rigid_jump_in_one_rotation_is_dropped(tmp_path):
    """One row's rotation off by 40 degrees: every motion to it breaks the angle invariant."""
    lines = (EXAMPLE / "robot.csv").read_text().splitlines()
    f = lines[8].split(",")
    R = se3.T_from_rotvec([0, 0, 0], [float(v) for v in f[4:7]]) @ \
        se3.T_from_rotvec([0, 0, 0], [np.radians(40), 0, 0])
    f[4:7] = [repr(float(v)) for v in se3.rotvec_from_T(R)]
    lines[8] = ",".join(f)
    (tmp_path / "robot.csv").write_text("\n".join(lines) + "\n")
    code, doc, _ = _solve(tmp_path, tmp_path / "robot.csv")
    assert code == 0
    assert {d["name"]: d["code"] for d in doc["samples"]["dropped"]} == {"img_007": "gross-outlier"}
    X = np.array(doc["transform"]["matrix"], float)
    assert se3.rotation_error_deg(TRUTH, X) < 0.1 and se3.translation_error_mm(TRUTH, X) < 1.0


@pytest.mark.parametrize("setup", ["eye-in-hand", "eye-to-hand"])
@pytest.mark.parametrize("units", ["m", "mm"])
@pytest.mark.parametrize("inverted", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_clean_data_loses_nothing_in_any_reading(setup, units, inverted, seed):
    s = make_scene(30, seed=seed, setup=setup, units=units, robot_noise_deg=0.05,
                   robot_noise_mm=0.3, camera_noise_deg=0.2, camera_noise_mm=1.0)
    R = se3.inv(s.T_base_tcp) if inverted else s.T_base_tcp
    chk = find_gross_outliers(R, s.T_cam_board)
    assert chk.dropped == 0, chk.reasons
    assert chk.figures["checked"]


@pytest.mark.parametrize("side", ["robot", "camera"])
@pytest.mark.parametrize("factor", [1e2, 1e5])
def test_a_position_far_outside_the_spread_is_found_on_either_side(side, factor):
    s = make_scene(20, seed=3, robot_noise_mm=0.3, camera_noise_mm=1.0)
    R, C = s.T_base_tcp.copy(), s.T_cam_board.copy()
    T = R if side == "robot" else C
    T[7, :3, 3] = T[7, :3, 3] * factor
    chk = find_gross_outliers(R, C)
    assert np.flatnonzero(~chk.keep).tolist() == [7]
    assert chk.reasons[7].code == "gross-outlier" and side in chk.reasons[7].detail


def test_a_swapped_camera_pose_pair_in_a_wide_set_is_dropped():
    s = make_scene(25, seed=4, camera_noise_deg=0.1, tilt_deg=40, roll_deg=90)
    C = s.T_cam_board.copy()
    C[[2, 11]] = C[[11, 2]]
    chk = find_gross_outliers(s.T_base_tcp, C)
    assert set(np.flatnonzero(~chk.keep)) <= {2, 11}


def test_more_than_a_minority_flagged_drops_nothing():
    """Many wild rows: the reading as a whole is wrong; the convention check must say so."""
    s = make_scene(12, seed=5)
    R = s.T_base_tcp.copy()
    R[:4, :3, 3] *= 1e5
    chk = find_gross_outliers(R, s.T_cam_board)
    assert chk.dropped == 0 and chk.figures["flagged"] == 4 and "nothing dropped" in chk.figures["note"]


def test_too_few_samples_are_not_judged():
    s = make_scene(outliers.MIN_SAMPLES - 1, seed=6)
    R = s.T_base_tcp.copy()
    R[0, :3, 3] *= 1e5
    chk = find_gross_outliers(R, s.T_cam_board)
    assert chk.dropped == 0 and chk.figures["checked"] is False


def test_many_samples_use_a_bounded_number_of_motions():
    s = make_scene(150, seed=7, camera_noise_deg=0.1)
    R = s.T_base_tcp.copy()
    R[40] = R[40] @ se3.T_from_rotvec([0, 0, 0], [0, np.radians(60), 0])
    pairs = outliers._partner_pairs(150)
    assert len(pairs) <= 150 * outliers.MAX_PARTNERS
    chk = find_gross_outliers(R, s.T_cam_board)
    assert np.flatnonzero(~chk.keep).tolist() == [40]
