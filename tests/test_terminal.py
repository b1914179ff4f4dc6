"""What a run prints speaks for handeye alone: OpenCV's own log lines silenced (each solver's failure
is in the result already), and the summary's conventions and notes as short sentences, each fact
said once (cli/summary.py, cli/main.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from cli.main import main, opencv_silenced
from cli.summary import _convention_lines, fallback_sentence

ROOT = Path(__file__).resolve().parents[1]

# Rotations all equal: Tsai has no informative motion and OpenCV logs an ERROR line for it.
_TSAI_FAILS = """
import numpy as np, cv2
R, t = [np.eye(3)] * 4, [np.zeros((3, 1))] * 4
cv2.calibrateHandEye(R, t, R, t, method=cv2.CALIB_HAND_EYE_TSAI)
"""


def _stderr_of(code: str, **env) -> str:
    full = {k: v for k, v in os.environ.items() if k not in ("OPENCV_LOG_LEVEL",
                                                             "HANDEYE_OPENCV_LOG_DEFAULTED")}
    full.update(env, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=full,
                          timeout=120).stderr


def test_opencv_log_is_silent_under_handeye_and_back_when_the_user_asks():
    assert "calibrateHandEyeTsai" in _stderr_of(_TSAI_FAILS)            # OpenCV alone logs it
    assert _stderr_of("import cli.main\n" + _TSAI_FAILS) == ""          # handeye's entry point
    assert "calibrateHandEyeTsai" in _stderr_of("import cli.main\n" + _TSAI_FAILS,
                                                OPENCV_LOG_LEVEL="ERROR")


def test_opencv_silenced_for_the_run_where_cv2_was_loaded_first(monkeypatch):
    cv2 = pytest.importorskip("cv2")
    log = cv2.utils.logging
    monkeypatch.setenv("HANDEYE_OPENCV_LOG_DEFAULTED", "1")
    log.setLogLevel(log.LOG_LEVEL_ERROR)
    try:
        with opencv_silenced():
            assert log.getLogLevel() == log.LOG_LEVEL_SILENT
        assert log.getLogLevel() == log.LOG_LEVEL_ERROR                 # restored after the run
        monkeypatch.delenv("HANDEYE_OPENCV_LOG_DEFAULTED")
        with opencv_silenced():                                         # the user's own level
            assert log.getLogLevel() == log.LOG_LEVEL_ERROR
    finally:
        log.setLogLevel(log.LOG_LEVEL_SILENT)


def _conventions(**over) -> dict:
    c = {"setup": "eye-in-hand", "setup_source": "option",
         "robot": {"holds": "T_base_tcp", "rotation": "rotvec", "units": "m"},
         "camera": {"holds": "T_cam_board", "rotation": "matrix", "units": "m"},
         "margin_rotation": None, "margin_units": 16224.3, "ties": []}
    return {**c, **over}


def test_conventions_are_short_sentences_each_fact_once():
    assoc = SimpleNamespace(conventions=_conventions(), notes=[
        "conventions: eye-in-hand (option); ... runner-up costs n/a (no alternative left open)",
        "camera direction: the board is in front of the camera as T_cam_board (100% of samples, "
        "0% read inverted)"])
    text = " ".join(" ".join(_convention_lines(assoc)).split())
    assert text.startswith("conventions Setup eye-in-hand, as the config says. Robot file: "
                           "T_base_tcp (rotation vectors, metres). Camera poses: T_cam_board "
                           "(rotation matrices, metres); the board is in front of the camera "
                           "(100% of samples, 0% read inverted).")
    assert "the next-best units fit 16,224 times worse." in text
    assert "The config left no other reading of directions and rotations open" in text
    for jargon in ("runner-up", "n/a", "(option", "(interpretation)", "(units)", "direction:"):
        assert jargon not in text, jargon
    assert text.count("T_cam_board") == 1 and text.count("in front of the camera") == 1
    assert all(len(line) <= 100 for line in _convention_lines(assoc))


def test_conventions_the_data_decided_and_ties_are_said_plainly():
    inferred = _conventions(setup_source="data (given the robot file holds T_base_tcp)",
                            margin_rotation=41.7,
                            robot={"holds": "T_tcp_base", "rotation": "euler-xyz-deg", "units": "mm"})
    notes = ["x", "setup eye-in-hand inferred from the data, assuming the robot file holds T_base_tcp"]
    text = " ".join(" ".join(_convention_lines(SimpleNamespace(conventions=inferred, notes=notes)))
                    .split())
    assert text.count("inferred from the data") == 1
    assert "Setup eye-in-hand, inferred from the data (assuming the robot file holds T_base_tcp)." in text
    assert "T_tcp_base (Euler angles xyz in degrees, millimetres)" in text
    assert "Of the readings the config left open, the next best fits 42 times worse" in text
    tie = _conventions(ties=[{"text": "reading both pose files inverted fits exactly as well"}])
    text = " ".join(" ".join(_convention_lines(SimpleNamespace(conventions=tie, notes=["x"])))
                    .split())
    assert "Undecided by the data: reading both pose files inverted fits exactly as well." in text
    assert "times worse" not in text


def test_fallback_is_one_sentence_without_its_figures():
    fb = {"requested": "new-mean", "used": "kronecker",
          "reason": "the robot turned about equally much about every axis (nearly equal "
                    "eigenvalues of the rotation covariance), so ... would let it (relative_gap="
                    "0.006455, min_gap=0.01)"}
    s = fallback_sentence(fb)
    assert s.startswith("The new mean could not determine X: the robot turned about equally much")
    assert s.endswith("would let it. The answer starts from Kronecker instead.")
    assert "relative_gap" not in s


def test_calibrate_summary_says_the_conventions_once(tmp_path, capsys):
    assert main(["calibrate", str(ROOT / "examples" / "isotropic_rotations" / "config.yaml"),
                 "-o", str(tmp_path / "o"), "--no-progress", "--no-report"]) == 0
    said = capsys.readouterr()
    assert said.err == ""
    assert said.out.count("Setup eye-in-hand") == 1 and "runner-up" not in said.out


@pytest.mark.parametrize("progress", ["--progress", "--no-progress"])
def test_a_warning_is_one_line_with_or_without_progress(tmp_path, capsys, progress):
    """A stated robot direction the data contradict (simulated, seeded): the convention check's
    warning reaches stderr once, with one "WARNING:", bars or not."""
    import yaml

    from pipeline.sim.simulate import simulate_dataset

    ds = simulate_dataset(tmp_path / "set", seed=7, setup="eye-in-hand", n=12, render=False,
                          camera_noise=(0.02, 0.2))
    cfg = {"name": "w", "setup": "eye-in-hand", "pair_by": "name", "method": "park",
           "robot_poses": {"path": str(ds.out_dir / "robot.csv"), "units": "m",
                           "rotation": "rotvec", "inverted": True},
           "camera_poses": {"path": str(ds.out_dir / "camera_poses.csv"), "units": "m",
                            "rotation": "rotvec"},
           "bootstrap": {"count": 10, "seed": 1}}
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    assert main(["calibrate", str(tmp_path / "c.yaml"), "-o", str(tmp_path / "o"), "--no-report",
                 progress]) == 0
    err = capsys.readouterr().err
    assert err.count("contradicted") == 1 and err.count("WARNING") == 1, err
    assert "handeye: WARNING: the stated options are contradicted by the data" in err
