"""Next steps from the data (pipeline.assess.advice), against seeded scenes with known truth: the
missing rotation axis is the one the motions lack, the linearised model's spread matches the spread
of the chain least squares under the noise it assumes, proposed views about the missing axis help
more than views about a covered one, and the steps name an action and the figure it changes."""

from __future__ import annotations

import numpy as np
import pytest

from fixtures.scenes import make_scene
from pipeline.assess import advice as adv
from pipeline.core import se3
from pipeline.core.setup import Setup


def _flat_scene(seed=0, setup="eye-in-hand", n=12):
    """Robot poses turning about the TCP's x and y only (no z): the missing axis is z.  The views
    are built from the truth, so the chain closes exactly."""
    rng = np.random.default_rng(seed)
    s = make_scene(n=2, seed=seed, setup=setup)
    P0 = s.T_base_tcp[0]
    P = []
    for _ in range(n):
        w = np.r_[rng.uniform(-0.35, 0.35, 2), 0.0]
        P.append(P0 @ se3.make_T(se3.so3_exp(w), rng.normal(0, 0.02, 3)))
    P = np.asarray(P)
    C = se3.inv(s.X) @ se3.inv(Setup(setup).robot_side(P)) @ s.W
    return P, C, s.X


@pytest.mark.parametrize("setup", ["eye-in-hand", "eye-to-hand"])
def test_missing_axis_is_the_one_the_motions_lack(setup):
    P, C, X = _flat_scene(setup=setup)
    cov = adv.rotation_coverage(P, setup)
    if setup == "eye-in-hand":          # motions in the TCP frame: no rotation about its z
        assert abs(cov["missing_axis"][2]) > 0.99 and "z axis" in cov["missing_axis_name"]
    assert cov["missing_share"] < 0.01
    assert cov["eigenvalues"] == sorted(cov["eigenvalues"]) and sum(cov["eigenvalues"]) == pytest.approx(1)


def test_model_spread_matches_the_chain_least_squares():
    """The model's X spread under camera noise (right perturbations of T_cam_board, as the model
    assumes) vs the spread of the polished answer over 40 seeded noise draws."""
    from pipeline.solve.motions import solve_poses

    deg, mm = 0.05, 0.3
    s0 = make_scene(n=12, seed=5)
    Q = Setup("eye-in-hand").robot_side(s0.T_base_tcp)
    J = adv._jacobian(Q, s0.X, s0.T_cam_board, s0.W)
    r_pred, t_pred = adv.spread(J, np.radians(deg), mm / 1000.0)
    dr, dt = [], []
    for k in range(40):
        rng = np.random.default_rng(100 + k)
        noise = se3.se3_exp(np.c_[rng.normal(0, np.radians(deg), (12, 3)),
                                  rng.normal(0, mm / 1000.0, (12, 3))])
        C = s0.T_cam_board @ noise
        X = solve_poses(s0.T_base_tcp, C, setup="eye-in-hand", method="kronecker", others=False,
                        refine=True).X
        dev = se3.se3_log(se3.inv(s0.X) @ X)
        dr.append(np.sum(dev[:3] ** 2))
        dt.append(np.sum((X[:3, 3] - s0.X[:3, 3]) ** 2))
    r_emp, t_emp = np.sqrt(np.mean(dr)), np.sqrt(np.mean(dt))
    print("model/empirical", r_pred / r_emp, t_pred / t_emp)
    assert 0.5 < r_pred / r_emp < 2.0, (r_pred, r_emp)
    assert 0.5 < t_pred / t_emp < 2.0, (t_pred, t_emp)


def test_views_about_the_missing_axis_help_most():
    P, C, X = _flat_scene(seed=3)
    cov = adv.rotation_coverage(P, "eye-in-hand")
    steps = adv.axis_steps(P, C @ se3.se3_exp(np.full(6, 1e-4)), X, "eye-in-hand", 1.0, 10.0, 0.5,
                           cov)
    assert len(steps) == 3
    assert "z axis" in steps[0]["action"]                      # best first: the missing one
    assert steps[0]["predicted"] < steps[-1]["predicted"] < steps[0]["now"] + 1e-9
    # The proposed views close the chain with the truth (the camera sees the same board).
    W = adv._world(Setup("eye-in-hand").robot_side(P), X, C)
    Pn, Cn = adv.proposed_views(P, X, W, "eye-in-hand", cov["missing_axis"])
    assert np.allclose(Setup("eye-in-hand").robot_side(Pn) @ X @ Cn, W, atol=1e-9)
    # Turning about the board keeps its origin where it was in the camera's view depth.
    assert np.allclose(np.linalg.norm(Cn[:, :3, 3], axis=1)[:2],
                       np.linalg.norm(C[0, :3, 3]), rtol=1e-9)


def test_distance_model_and_view_limit():
    s = make_scene(n=10, seed=2, camera_noise_deg=0.02, camera_noise_mm=0.2)
    Q = Setup("eye-in-hand").robot_side(s.T_base_tcp)
    J = adv._jacobian(Q, s.X, s.T_cam_board, s.W)
    near = adv.distance_for_target(J, 1e-3, 1e-3, 0.5, 5.0, 1.0, target_mm=3.0, low_m=0.1)
    assert near["distance_m"] is not None and near["distance_m"] < 1.0
    assert near["predicted_at_distance_mm"] <= 3.0
    assert adv.error_at_distance_mm(0.5, 5.0, 1.0) == pytest.approx(5.0 + 1000 * np.radians(0.5))
    blocked = adv.distance_for_target(J, 1e-3, 1e-3, 0.5, 5.0, 1.0, target_mm=3.0, low_m=0.9)
    assert blocked["distance_m"] is None and blocked["closest_at_mm"] > 3.0
    # A 0.25 m board, fx 500 px, 640 px wide: it fills 80 % of the width at 0.244 m.
    assert adv.min_view_distance_m(0.25, 500.0, 640.0) == pytest.approx(0.25 * 500 / 512)


def test_next_steps_name_an_action_and_the_figure():
    P, C, X = _flat_scene(seed=4)
    C = C @ se3.se3_exp(np.random.default_rng(0).normal(0, 2e-4, (len(C), 6)))
    unc = {"rotation_deg": 1.5, "translation_mm": 40.0}
    th = {"good_at_distance_mm": 3.0, "min_samples_good": 16, "good_reprojection_px": 1.0}
    out = adv.next_steps(P, C, X, "eye-in-hand", uncertainty=unc, working_distance_m=0.5,
                         thresholds=th, level="unreliable", names=[f"s{i}" for i in range(len(P))],
                         influence=[{"image": f"s{i}", "rotation_deg": 0.01, "translation_mm": 0.1 * i}
                                    for i in range(len(P))],
                         samples_used=len(P), setup_source="data (given the robot file holds T_base_tcp)")
    kinds = [s["kind"] for s in out["steps"]]
    assert kinds[:2] == ["rotation-axis", "distance"] and {"samples", "influence", "setup"} <= set(kinds)
    first = out["steps"][0]
    assert "z axis" in first["action"] and first["figure"] == "error at the working distance"
    assert first["predicted"] < first["now"]
    assert "s11" in next(s for s in out["steps"] if s["kind"] == "influence")["action"]
    assert "--setup eye-to-hand" in out["steps"][-1]["action"]
    good = adv.next_steps(P, C, X, "eye-in-hand", uncertainty=unc, working_distance_m=0.5,
                          thresholds=th, level="good")
    assert good["steps"] == [] and good["rotation_coverage"]["missing_share"] < 0.01
