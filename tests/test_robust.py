"""The robust solve, failed solvers, observability from the rotations present, the free camera
scale: seeded synthetic sets with known truth (pipeline.sim.simulate)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.assess.verdict import judge
from pipeline.core import se3
from pipeline.core.errors import SolveError
from pipeline.core.setup import Setup
from pipeline.sim.simulate import perturb, simulate_poses, pose_csv_text
from pipeline.solve.motions import solve_poses
from pipeline.solve.robust import consensus, solve_with_consensus
from pipeline.solve.robust import estimate_camera_scale
from pipeline.solve.scale import scaled


def _noisy(seed, setup="eye-in-hand", n=30, cam=(0.2, 1.0), robot=(0.05, 0.3)):
    rng = np.random.default_rng(seed)
    sp = simulate_poses(seed=seed, setup=setup, n=n)
    return (sp, perturb(sp.T_base_tcp, rng, *robot), perturb(sp.T_cam_board, rng, *cam), rng)


def _gross(C, rng, share):
    n = len(C)
    idx = rng.choice(n, int(round(share * n)), replace=False)
    C = C.copy()
    for i in idx:
        w = rng.normal(size=3)
        C[i] = C[i] @ se3.make_T(se3.so3_exp(w / np.linalg.norm(w) * np.radians(rng.uniform(10, 90))),
                                 rng.normal(size=3) * 0.1)
    return C, np.sort(idx)


def _default(setup):
    return lambda P, C, keep=None: solve_poses(P, C, setup=setup, others=False, fallback="kronecker")


def _err_mm(truth, X):
    return float(se3.translation_error_mm(truth, X))


@pytest.mark.parametrize("setup", ["eye-in-hand", "eye-to-hand"])
def test_forty_percent_gross_outliers_rejected_within_1_5x_of_inlier_only(setup):
    robust, inlier_only, plain = [], [], []
    for seed in range(6):
        sp, P, C, rng = _noisy(seed, setup)
        Cg, idx = _gross(C, rng, 0.4)
        keep = np.setdiff1d(np.arange(len(C)), idx)
        solve = _default(setup)
        sol = solve_with_consensus(P, Cg, setup, solve)
        assert sol.diagnostics["consensus"]["dropped"] == idx.tolist()
        assert len(sol.diagnostics["consensus"]["details"]) == len(idx)
        robust.append(_err_mm(sp.X, sol.X))
        inlier_only.append(_err_mm(sp.X, solve(P[keep], C[keep]).X))
        plain.append(_err_mm(sp.X, solve(P, Cg).X))
    assert np.median(robust) <= 1.5 * np.median(inlier_only)
    assert np.median(plain) > 10 * np.median(robust)       # what the consensus is for


def test_clean_set_keeps_every_sample_and_the_same_answer():
    for seed in range(4):
        sp, P, C, _ = _noisy(seed, n=25)
        solve = _default("eye-in-hand")
        sol = solve_with_consensus(P, C, "eye-in-hand", solve)
        assert sol.diagnostics["consensus"]["n_outliers"] == 0
        assert "dropped" not in sol.diagnostics["consensus"]
        assert np.allclose(sol.X, solve(P, C).X)


def test_no_consensus_is_refused_with_figures():
    sp, P, C, rng = _noisy(3, n=20)
    Cg, _ = _gross(C, rng, 0.75)
    with pytest.raises(SolveError, match="no consensus") as e:
        consensus(Setup("eye-in-hand").robot_side(P), Cg)
    assert e.value.figures["n_samples"] == 20


def test_outliers_dropped_with_reasons_through_the_pipeline(tmp_path):
    from pipeline.run.calibration import Outputs, run_calibration
    from pipeline.run.config import config_from_mapping

    sp, P, C, rng = _noisy(11, n=30)
    Cg, idx = _gross(C, rng, 0.4)
    names = [f"v{i:02d}" for i in range(len(P))]
    (tmp_path / "r.csv").write_text(pose_csv_text(names, P))
    (tmp_path / "c.csv").write_text(pose_csv_text(names, Cg))
    cfg = config_from_mapping({}, tmp_path, overrides={
        "robot_poses": str(tmp_path / "r.csv"), "camera_poses": str(tmp_path / "c.csv"),
        "setup": "eye-in-hand", "check_conventions": False, "pair_check": False,
        "bootstrap": {"count": 20}})
    run = run_calibration(cfg, Outputs(result=tmp_path / "h.yaml"), report=False)
    doc = run.result
    dropped = {d["name"]: d["code"] for d in doc["samples"]["dropped"]}
    assert dropped == {names[i]: "consensus-outlier" for i in idx}
    X = np.asarray(doc["transform"]["matrix"])
    assert _err_mm(sp.X, X) < 5.0
    assert any(c["check"] == "outliers" and c["level"] == "usable"
               for c in doc["verdict"]["checks"])


def test_failed_tsai_is_recorded_not_answered():
    rng = np.random.default_rng(0)
    X = se3.make_T(se3.so3_exp(rng.normal(0, 1, 3)), rng.normal(0, 0.1, 3))
    W = se3.make_T(se3.so3_exp(rng.normal(0, 1, 3)), rng.normal(0, 0.5, 3))
    P = np.stack([se3.make_T(se3.so3_exp(np.radians(1.0) * rng.normal(0, 1, 3)),
                             rng.normal(0, 0.1, 3)) for _ in range(12)])
    C = se3.inv(P @ X) @ W
    sol = solve_poses(P, C, setup="eye-in-hand", others=True, fallback="kronecker")
    assert "tsai" not in sol.answers and "tsai" not in sol.distances
    assert "not enough informative motions" in sol.diagnostics["failures"]["tsai"]
    # a failed entry in the distances is left out of the consensus
    v = judge(solver_distances={"park": {"rotation_deg": 0.01, "translation_mm": 0.1},
                                "tsai": {"rotation_deg": None, "translation_mm": None,
                                         "error": "failed"}})
    assert "tsai" not in v.checks[-1]["text"]


def test_small_rotations_are_never_good_on_observability():
    # A set like the real UR one: relative rotations of a few degrees, under 20 at most.
    rng = np.random.default_rng(4)
    P = np.stack([se3.make_T(se3.so3_exp(np.radians(4.0) * rng.normal(0, 1, 3)),
                             rng.normal(0, 0.1, 3)) for _ in range(20)])
    X = se3.make_T(se3.so3_exp(rng.normal(0, 1, 3)), rng.normal(0, 0.1, 3))
    C = se3.inv(P @ X) @ se3.make_T(np.eye(3), [0.5, 0, 0])
    sol = solve_poses(P, C, setup="eye-in-hand", others=False)
    obs = sol.observability
    assert obs["rotation_deg_max"] < 25 and obs["axis_spread_deg"] > 10
    v = judge(observability=obs)
    levels = [c["level"] for c in v.checks if c["check"] == "observability"]
    assert "good" in levels and set(levels) != {"good"}    # spread good, angles not
    assert v.figures["rotation_deg_p90"] == pytest.approx(obs["rotation_deg_p90"])
    assert v.figures["rotation_axes_frame"] == "tool" and len(v.figures["rotation_about_deg"]) == 3
    # wide rotations are good
    sp, P2, C2, _ = _noisy(1, n=20)
    v2 = judge(observability=solve_poses(P2, C2, others=False).observability)
    assert {c["level"] for c in v2.checks if c["check"] == "observability"} == {"good"}


def test_weakest_rotation_axis_is_the_one_missing():
    from pipeline.solve.motions import motion_frame, rotation_figures

    rng = np.random.default_rng(2)
    # motions turning tens of degrees about axes in the x-y plane, hardly about z
    w = np.radians(30.0) * rng.normal(0, 1, (40, 3)) * np.array([1.0, 1.0, 0.02])
    A = se3.make_T(se3.so3_exp(w), rng.normal(0, 0.1, (40, 3)))
    f = rotation_figures(A, motion_frame("eye-to-hand"))
    assert f["rotation_axes_frame"] == "base" and motion_frame("eye-in-hand") == "tool"
    assert f["rotation_about_deg"][0] < 0.1 * f["rotation_about_deg"][1]
    assert abs(f["weakest_rotation_axis"][2]) > 0.99
    assert f["weakest_rotation_axis_name"].startswith("z")


@pytest.mark.parametrize("k", [0.1, 0.35, 3.0, 10.0])
def test_free_camera_scale_matches_the_metric_solve(k):
    setup = "eye-in-hand" if k < 1 else "eye-to-hand"
    sp, P, C, _ = _noisy(int(10 * k), setup, n=30, cam=(0.05, 0.2), robot=(0.02, 0.1))
    metric = _default(setup)(P, C).X
    est = estimate_camera_scale(P, scaled(C, k), setup)
    assert abs(est["scale"] * k - 1) < 0.005
    X = _default(setup)(P, scaled(C, k * est["scale"])).X
    assert se3.rotation_error_deg(metric, X) < 0.1 and se3.translation_error_mm(metric, X) < 1.0


def test_free_camera_scale_through_solve(tmp_path, capsys):
    from cli.main import main
    from pipeline.core.fileio import read_yaml

    sp, P, C, _ = _noisy(5, "eye-in-hand", n=25, cam=(0.05, 0.2), robot=(0.02, 0.1))
    names = [f"v{i:02d}" for i in range(len(P))]
    (tmp_path / "r.csv").write_text(pose_csv_text(names, P))
    (tmp_path / "c.csv").write_text(pose_csv_text(names, scaled(C, 4.0)))
    args = ["solve", "--robot-poses", str(tmp_path / "r.csv"), "--camera-poses",
            str(tmp_path / "c.csv"), "--setup", "eye-in-hand", "--bootstrap", "10"]
    assert main(args + ["--camera-scale", "free", "-o", str(tmp_path / "free.yaml")]) == 0
    doc = read_yaml(tmp_path / "free.yaml")
    cs = doc["pairing"]["camera_scale"]
    assert cs["mode"] == "free" and abs(cs["scale"] * 4.0 - 1) < 0.005
    X = np.asarray(doc["transform"]["matrix"])
    assert se3.rotation_error_deg(sp.X, X) < 0.1 and se3.translation_error_mm(sp.X, X) < 2.0
    # the default measures the scale: answered at the fitted scale, and said so
    assert main(args + ["-o", str(tmp_path / "measured.yaml")]) == 0
    doc = read_yaml(tmp_path / "measured.yaml")
    cs = doc["diagnostics"]["camera_scale"]
    assert cs["applied"] and abs(cs["scale"] * 4.0 - 1) < 0.005
    assert any("fitted scale" in r for r in doc["verdict"]["reasons"])
    X = np.asarray(doc["transform"]["matrix"])
    assert se3.translation_error_mm(sp.X, X) < 2.0
    # --camera-scale 1 forces metric: the same files are no answer (refused or far off)
    code = main(args + ["--camera-scale", "1", "-o", str(tmp_path / "metric.yaml")])
    if code == 0 and (tmp_path / "metric.yaml").exists():
        doc = read_yaml(tmp_path / "metric.yaml")
        assert not doc["diagnostics"]["camera_scale"]["applied"]
        Xm = np.asarray(doc["transform"]["matrix"])
        assert se3.translation_error_mm(sp.X, Xm) > 5.0


def test_sweep_counts_and_baselines():
    from pipeline.bench.sweep import run_sweep, sweep_tables

    res = run_sweep(3, seed=2, bootstrap=10)
    assert len(res.rows) == 3
    for r in res.rows:
        assert r["exit"] in (0, 2, 3) and "kron_err_mm" in r and "ransac_err_mm" in r
        if r["exit"] == 0:
            assert r["confident_wrong"] == (r["err_deg"] > 5 * r["unc_deg"]
                                            or r["err_mm"] > 5 * r["unc_mm"])
    counts, refusals, errors, by_kind = sweep_tables(res)
    assert counts.rows[0] == ("sequences", "3")
    assert "confident wrong" in counts.plain() and "ransac" in errors.plain()
    assert sum(int(r[2]) for r in refusals.rows) == sum(r["exit"] != 0 for r in res.rows)
    assert sum(int(r[2]) for r in by_kind.rows) == 3 and "inlier-only" in by_kind.plain()


def test_sweep_rows_read_back(tmp_path):
    from pipeline.bench.sweep import SweepResult, read_sweep, sweep_tables, write_sweep

    rows = [{"seed": 1, "kind": "continuous", "setup": "eye-in-hand", "outliers": 0.4, "exit": 3,
             "message": "the robot/camera pairs do not fit together (12 of 40 motions)"},
            {"seed": 2, "kind": "stations", "setup": "eye-to-hand", "outliers": 0.0, "exit": 0,
             "verdict": "good", "err_deg": 0.1, "err_mm": 1.0, "unc_deg": 0.2, "unc_mm": 2.0,
             "inlier_err_mm": 0.5, "confident_wrong": False}]
    back = read_sweep(write_sweep(SweepResult(rows), tmp_path))
    assert back.rows[0]["exit"] == 3 and back.rows[1]["confident_wrong"] is False
    assert back.rows[1]["err_mm"] == pytest.approx(1.0)
    _, refusals, _, by_kind = sweep_tables(back)
    assert refusals.rows == (("3", "the robot/camera pairs do not fit together", "1",
                              "continuous 1", "40%"),)
    row = [r for r in by_kind.rows if r[0] == "stations" and r[1] == "0%"][0]
    assert row[6] == "2"             # 1.0 mm against the inlier-only 0.5 mm


def test_cheirality_stays_decisive_with_a_few_gross_outliers_behind_the_camera():
    """Gross outlier poses (10-90 deg, 50-300 mm) put a few boards behind the camera: 6 % of the
    samples with 40 % outliers in the sweep; cheirality still decides the camera file's direction
    (a tie decided by default there read an inverted file the wrong way round and the setup with
    it), and a third of the boards behind is still undecided."""
    from pipeline.poses.conventions import camera_direction_prior

    sp, _, C, rng = _noisy(41, n=50)
    C = C.copy()
    C[rng.choice(50, 4, replace=False), 2, 3] *= -1.0       # 8 % behind
    assert camera_direction_prior(C)[0] is False
    assert camera_direction_prior(se3.inv(C))[0] is True
    C[:17, 2, 3] = -np.abs(C[:17, 2, 3])
    assert camera_direction_prior(C)[0] is None


def test_a_flipped_setup_is_scored_against_the_truth_not_as_a_placeholder(tmp_path):
    # Seed 31 (continuous, 20 % outliers, camera file inverted and not stated): the board is off
    # the camera axis in half the rows, so cheirality cannot decide the direction; the tied
    # reading is the other setup.  Its answer must be measured against the truth (the sweep
    # scored a flip as 180 deg / 10 m, a "confident wrong" 7.7x over a stated 1.29 m) and called
    # unreliable, within the stated figure.
    from pipeline.bench.sweep import make_sequence, solve_sequence
    row = solve_sequence(make_sequence(31, tmp_path), bootstrap=20)
    assert row["exit"] == 0
    assert row["setup_flipped"] and row["verdict"] == "unreliable"
    assert row["err_mm"] < 5000 and row["err_mm"] <= row["unc_mm"]
    assert not row["confident_wrong"]
