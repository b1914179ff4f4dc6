"""`handeye bench pipeline --fresh-process --stages`: the CPU breakdown of a fresh calibrate (no
timing asserted: only that every stage is there and the figures add up)."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.bench import stages as st

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "eye_in_hand" / "config.yaml"


def _fake(scale: float) -> dict:
    return {"code": 0, "interpreter": 0.04 * scale, "cli_imports": 0.02, "stage_modules": 0.1,
            "main": 1.0, "cli_rest": 0.1 * scale, "imports_total": 0.3,
            "stages": {label: 0.01 * scale for label, _, _ in st.STAGES},
            "imports": {"cli imports": 0.02, "detect": 0.005 * scale}, "process_cpu": scale,
            "children_cpu": 0.0, "missing": []}


def test_summary_takes_medians_and_leaves_failed_runs_out():
    s = st.summarise_stages([_fake(1.0), _fake(3.0), _fake(2.0), {"code": 1, "error": "boom"}])
    assert s["runs"] == 3 and s["failed"] == 1
    assert s["process_cpu"] == pytest.approx(2.0) and s["interpreter"] == pytest.approx(0.08)
    assert s["stages"]["detect"] == pytest.approx(0.02) and s["imports"]["detect"] == pytest.approx(0.01)
    text = st.format_stages(s)
    for label, _, depth in st.STAGES:
        assert ("  " * depth + label) in text
    assert "median of 3" in text


@pytest.mark.slow
def test_a_fresh_calibrate_is_broken_down_by_stage(tmp_path):
    runs = st.run_stages(EXAMPLE, tmp_path, runs=1)
    r = runs[0]
    assert r.get("code") == 0, r
    assert not r["missing"]
    assert set(r["stages"]) == {label for label, _, _ in st.STAGES}
    top = sum(r["stages"][label] for label, _, depth in st.STAGES if depth == 1)
    # The stages and the rest of main add up to main; the whole is inside the process's CPU.
    assert r["cli_rest"] + top == pytest.approx(r["main"], rel=1e-6)
    assert r["main"] + r["cli_imports"] + r["stage_modules"] <= r["process_cpu"] + 0.05
    assert 0 < r["imports_total"] < r["process_cpu"]
    assert (tmp_path / "stages-run" / "handeye.yaml").is_file()
    bare = st.run_bare(EXAMPLE, tmp_path, runs=1)
    assert bare["runs"] == 1 and bare["calls"]["calibrateCamera"] > 0
    assert "bare script" in st.format_stages({**st.summarise_stages(runs), "bare": bare})
