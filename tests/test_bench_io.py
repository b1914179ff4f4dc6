"""`handeye bench io`'s harness on a small log: the readers it times all run (the whole processes
exit 0), the log read whole is the row-by-row reading, and every bad pose file of the manifest gives
its recorded message, line and field.  No timing is asserted (the benchmark reports it)."""

from __future__ import annotations

import numpy as np

from pipeline.bench.io import IoConfig, io_tables, run_io, write_robot_log
from pipeline.poses.readers import read_poses


def test_the_robot_log_is_a_ur_rtde_recording(tmp_path):
    path = tmp_path / "log.csv"
    n = write_robot_log(path, 20_000, seed=3)
    s = read_poses(path, kind="robot")
    assert len(s) == n and s.form.format == "ur_rtde-csv" and s.form.units == "m"
    assert s.form.rotation == "rotvec" and s.form.time_field == "timestamp"
    assert np.all(np.diff(s.t_s) > 0)


def test_bench_io_harness(tmp_path):
    res = run_io(IoConfig(size_mb=0.05, repeats=1, row_repeats=1))
    readers = [r["reader"] for r in res["rows"]]
    assert len(readers) == 6 and any("handeye poses" in r for r in readers)
    assert any("numpy.loadtxt(FILE)" in r for r in readers)
    assert all(r["note"].startswith("exit 0") for r in res["rows"] if "whole process" in r["reader"])
    assert res["same_as_rows"] is True
    assert res["bad"] and all(b["ok"] for b in res["bad"]), [b for b in res["bad"] if not b["ok"]]
    notes = io_tables(res)[0].notes
    assert any("bad pose files give the manifest's message" in n and n.startswith("PASS")
               for n in notes)
    assert any("the CPU of the bare loadtxt process" in n for n in notes)
