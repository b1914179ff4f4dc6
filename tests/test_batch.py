"""Batch mode split and joined: `--jobs` (configs in worker processes) and `--shard K/N` give the
rows of one sequential run, and `handeye summary` merges the shards' summaries into its table."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.core.errors import InputError
from pipeline.run.batch import merge_summaries, parse_shard, run_batch

ROOT = Path(__file__).resolve().parents[1]


def _batch_folder(tmp_path) -> Path:
    """Five pose-pair configs (simulated, seeded; one the wrong setup for its data, one with a
    file that is missing, so failed rows are merged too) in one folder."""
    from pipeline.sim.simulate import simulate_dataset

    folder = tmp_path / "batch"
    folder.mkdir()
    for k, seed in enumerate((3, 4, 5, 6)):
        ds = simulate_dataset(tmp_path / f"set{k}", seed=seed, setup="eye-in-hand", n=12,
                              render=False, camera_noise=(0.02, 0.2))
        cfg = {"name": "cell" if k < 2 else f"cell{k}", "setup": "eye-in-hand",
               "robot_poses": {"path": str(ds.out_dir / "robot.csv"), "units": "m",
                               "rotation": "rotvec"},
               "camera_poses": {"path": str(ds.out_dir / "camera_poses.csv"), "units": "m",
                                "rotation": "rotvec"},
               "pair_by": "name", "method": "kronecker",
               "ground_truth": str(ds.out_dir / "ground_truth.yaml"),
               "bootstrap": {"count": 10, "seed": 1}}
        if k == 3:
            cfg["setup"] = "eye-to-hand"
            cfg["thresholds"] = {"good_rotation_deg": 1e-9, "usable_rotation_deg": 1e-9}
        (folder / f"c{k}.yaml").write_text(yaml.safe_dump(cfg))
    bad = dict(cfg, name="missing", robot_poses={"path": str(tmp_path / "nowhere.csv")})
    (folder / "c4.yaml").write_text(yaml.safe_dump(bad))
    return folder


def _rows(summary_dir: Path) -> list[dict]:
    """The summary's rows, each result path made relative to the folder it was written into."""
    rows = json.loads((summary_dir / "summary.json").read_text())["calibrations"]
    out = []
    for r in rows:
        r = dict(r)
        if r["result"]:
            parts = Path(r["result"]).parts
            r["result"] = "/".join(parts[-2:])          # subfolder/handeye.yaml
        out.append(r)
    return out


def test_shards_merged_equal_one_run_and_jobs_equal_one_job(tmp_path):
    from cli.main import main

    folder = _batch_folder(tmp_path)
    code_whole = main(["calibrate", str(folder), "-o", str(tmp_path / "whole"), "--no-report",
                       "--jobs", "1"])
    whole = _rows(tmp_path / "whole")
    assert [r["index"] for r in whole] == [0, 1, 2, 3, 4]
    # The repeated name gets its suffix in every split, as in the whole run.
    assert [r["name"] for r in whole][:2] == ["cell", "cell"]
    assert whole[1]["result"].startswith("cell-2/")
    assert whole[3]["status"] in ("unreliable", "failed") and whole[4]["status"] == "failed"
    assert code_whole == 3

    for k in (1, 2):
        assert main(["calibrate", str(folder), "-o", str(tmp_path / f"shard{k}"), "--no-report",
                     "--shard", f"{k}/2", "--jobs", "1"]) in (0, 3)
    shard1 = json.loads((tmp_path / "shard1" / "summary.json").read_text())
    assert shard1["shard"] == "1/2" and shard1["configs_total"] == 5
    assert [r["index"] for r in shard1["calibrations"]] == [0, 2, 4]
    code = main(["summary", str(tmp_path / "shard2"), str(tmp_path / "shard1"), "-o",
                 str(tmp_path / "merged")])
    assert code == code_whole
    assert _rows(tmp_path / "merged") == whole
    merged_doc = json.loads((tmp_path / "merged" / "summary.json").read_text())
    assert merged_doc["passed"] is False and "shard" not in merged_doc

    rows2 = run_batch(sorted(folder.glob("c*.yaml")), tmp_path / "two_jobs", report=False, jobs=2)
    assert [r.index for r in rows2] == [0, 1, 2, 3, 4]
    assert _rows(tmp_path / "two_jobs") == whole

    # A shard given twice is refused, naming the summary.
    with pytest.raises(InputError, match="in two summaries"):
        merge_summaries([tmp_path / "shard1", tmp_path / "shard1"])
    with pytest.raises(InputError, match="summary.json"):
        merge_summaries([tmp_path / "nothing-here"])
    # One shard alone is not the batch: the configs it lacks are named.
    with pytest.raises(InputError, match=r"2 missing \(configs 2, 4\)"):
        merge_summaries([tmp_path / "shard1"])
    with pytest.raises(InputError, match="only shards"):
        merge_summaries([tmp_path / "shard1", tmp_path / "whole"])


def test_rows_come_in_as_each_config_ends_with_jobs(tmp_path):
    folder = _batch_folder(tmp_path)
    seen = []
    rows = run_batch(sorted(folder.glob("c*.yaml")), tmp_path / "o", report=False, jobs=2,
                     on_row=lambda row, done, total: seen.append((row.index, done, total)))
    assert [d for _, d, _ in seen] == [1, 2, 3, 4, 5] and {t for _, _, t in seen} == {5}
    assert sorted(i for i, _, _ in seen) == [r.index for r in rows] == [0, 1, 2, 3, 4]
    shard = []
    run_batch(sorted(folder.glob("c*.yaml")), tmp_path / "s", report=False, jobs=2,
              shard=(2, 2), on_row=lambda row, done, total: shard.append((row.index, total)))
    assert sorted(shard) == [(1, 2), (3, 2)]


def test_jobs_draw_one_bar_over_the_configs_and_say_each_failure_once(tmp_path):
    """Through the CLI on a terminal (rich's TTY_COMPATIBLE / TTY_INTERACTIVE stand for one):
    one bar over the configs, no stage bars from the workers, each failure said once."""
    folder = _batch_folder(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(ROOT), TTY_COMPATIBLE="1", TTY_INTERACTIVE="1")
    done = subprocess.run([sys.executable, "-m", "cli.main", "calibrate", str(folder), "--jobs",
                           "2", "--progress", "--no-report", "-o", str(tmp_path / "o")],
                          capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 3, done.stderr
    assert "configs" in done.stderr and "5/5" in done.stderr
    for stage in ("bootstrap", "leave-one-out", "detecting"):
        assert stage not in done.stderr
    assert done.stderr.count("handeye: config 4 cell3 (") == 1       # its data are eye-to-hand
    assert done.stderr.count("handeye: config 5 c4 (") == 1     # its pose file is not there
    assert "nowhere.csv" in done.stderr and done.stderr.count("handeye: config") == 2
    assert "5 calibrations, 3 passed, 2 failed" in done.stdout


def test_without_bars_each_failure_is_still_said_as_it_ends(tmp_path):
    """A CI log (stderr not a terminal, --no-progress): no bars, the same failure lines."""
    folder = _batch_folder(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    done = subprocess.run([sys.executable, "-m", "cli.main", "calibrate", str(folder), "--jobs",
                           "2", "--no-progress", "--no-report", "-o", str(tmp_path / "o")],
                          capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 3, done.stderr
    assert "5/5" not in done.stderr
    assert done.stderr.count("handeye: config 4 cell3 (") == 1
    assert done.stderr.count("handeye: config 5 c4 (") == 1
    assert done.stderr.count("handeye: config") == 2


@pytest.mark.parametrize("text", ["0/2", "3/2", "1", "a/b", "1/0", "-1/2"])
def test_bad_shard_is_one_input_error(text):
    with pytest.raises(InputError, match="--shard"):
        parse_shard(text)


def test_shard_option_parsed():
    assert parse_shard("2/3") == (2, 3)


@pytest.mark.parametrize("text,names", [('{"calibrations": [{"name": 1, "bogus": 2}]}',
                                         "calibrations[0] lacks config, status"),
                                        ("[1, 2]", "a 'calibrations' list"),
                                        ('{"calibrations": [3]}', "calibrations[0] lacks name")])
def test_a_summary_of_another_shape_names_what_it_lacks(tmp_path, text, names):
    (tmp_path / "summary.json").write_text(text)
    with pytest.raises(InputError, match=re.escape(names)):
        merge_summaries([tmp_path])
