"""`handeye bench pipeline --fresh-process --stages`: the CPU breakdown of a fresh calibrate (no
timing asserted: only that every stage is there and the figures add up)."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.bench import stages as st

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "eye_in_hand" / "config.yaml"


def _fake(scale: float) -> dict:
    return {"code": 0, "interpreter": 0.04 * scale, "outside_stages": 0.1 * scale,
            "imports_total": 0.3, "stages": {name: 0.01 * scale for name in st.STAGES},
            "imports": {"typer": 0.02, "cv2": 0.005 * scale}, "process_cpu": scale,
            "children_cpu": 0.0, "missing": []}


def test_summary_takes_medians_and_leaves_failed_runs_out():
    s = st.summarise_stages([_fake(1.0), _fake(3.0), _fake(2.0), {"code": 1, "error": "boom"}])
    assert s["runs"] == 3 and s["failed"] == 1
    assert s["process_cpu"] == pytest.approx(2.0) and s["interpreter"] == pytest.approx(0.08)
    assert s["stages"]["detect"] == pytest.approx(0.02) and s["imports"]["cv2"] == pytest.approx(0.01)
    text = st.format_stages(s)
    for name in st.STAGES:
        assert ("  " + name) in text
    assert "median of 3" in text and "boom" in text


def test_importtime_lines_are_summed_by_top_level_package():
    err = ("import time: self [us] | cumulative | imported package\n"
           "import time:       100 |        100 |   numpy.core\n"
           "import time:       200 |       3000 | numpy\n"
           "import time:        50 |         50 | numpy.linalg\n"
           "import time:       400 |       1000 | cv2\n"
           "handeye: something else\n")
    assert st.parse_importtime(err) == pytest.approx({"numpy": 0.00035, "cv2": 0.0004})


@pytest.mark.slow
def test_a_fresh_calibrate_is_broken_down_by_stage(tmp_path):
    runs = st.run_stages(EXAMPLE, tmp_path, runs=1)
    r = runs[0]
    assert r.get("code") == 0, r
    assert not set(r["missing"]) - {"refine"}           # refine runs only where it is asked for
    assert set(r["stages"]) | set(r["missing"]) == set(st.STAGES)
    # Every stage read from stages.json spent CPU; together they are a part of the process's CPU,
    # and what lies outside them (the imports at least) is more than nothing.
    assert all(v > 0 for v in r["stages"].values())
    assert r["interpreter"] + sum(r["stages"].values()) < r["process_cpu"]
    assert r["outside_stages"] > 0
    assert 0 < r["imports_total"] < r["wall_s"]         # -X importtime measures wall time
    assert (tmp_path / "stages-run" / "handeye.yaml").is_file()
    bare = st.run_bare(EXAMPLE, tmp_path, runs=1)
    assert bare["runs"] == 1 and bare["calls"]["calibrateCamera"] > 0
    assert "bare script" in st.format_stages({**st.summarise_stages(runs), "bare": bare})
