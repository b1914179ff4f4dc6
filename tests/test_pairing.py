"""Pairing by index, name and time against seeded ground truth; interpolation never extrapolates and
refuses gaps; image times from a sidecar CSV or file names."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.core import se3
from pipeline.core.errors import InputError, SyncError
from pipeline.associate.pairing import (default_pair_by, image_times_from_names, interpolate_poses, pair,
                              pair_by_index, pair_by_name, pair_by_time, read_image_times)
from pipeline.poses.records import PoseForm, pose_series


def screw_motion(t):
    """Constant angular velocity about a fixed axis and constant linear velocity: slerp + linear
    interpolation reproduce it exactly between any two samples."""
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    R0 = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
    w = 0.7  # rad/s
    R = R0 @ se3.so3_exp(np.outer(t, axis) * w)
    p = np.array([0.4, 0.1, 0.3]) + np.outer(t, [0.05, -0.02, 0.01])
    return se3.make_T(R, p)


def series(T, t=None, names=None, kind="robot"):
    return pose_series(kind, T, t_s=t, names=names, source="mem", form=PoseForm.fixed("mem", kind))


def test_interpolation_is_exact_on_a_screw_motion():
    t = np.arange(0, 2.0, 0.008)                 # 125 Hz
    rob = series(screw_motion(t), t)
    tq = np.random.default_rng(0).uniform(0.01, 1.98, 50)
    it = interpolate_poses(rob, tq)
    assert it.keep.all() and not it.reasons
    truth = screw_motion(tq)
    assert np.max(se3.rotation_error_deg(truth, it.T)) < 1e-9
    assert np.max(se3.translation_error_mm(truth, it.T)) < 1e-9
    # exact hits return the sample itself
    it2 = interpolate_poses(rob, t[[0, 10, -1]])
    assert it2.keep.all() and np.allclose(it2.T, rob.T_base_tcp[[0, 10, -1]])


def test_no_extrapolation_and_gaps_refused():
    t = np.r_[np.arange(0, 1.0, 0.01), np.arange(1.5, 2.0, 0.01)]   # a 0.51 s hole
    rob = series(screw_motion(t), t)
    it = interpolate_poses(rob, [-0.001, 0.5, 1.2, 1.985, 2.5], max_gap_s=0.05)
    assert it.keep.tolist() == [False, True, False, True, False]
    assert "before the robot log" in it.reasons[0] and "no extrapolation" in it.reasons[0]
    assert "apart" in it.reasons[2] and "after the robot log" in it.reasons[4]
    # refused rows hold the nearest sample, never an interpolation across the gap
    assert np.allclose(it.T[0], rob.T_base_tcp[0]) and np.allclose(it.T[4], rob.T_base_tcp[-1])
    # default max gap: 3x the median interval also refuses the hole
    assert not interpolate_poses(rob, [1.2]).keep[0]
    with pytest.raises(SyncError):
        interpolate_poses(series(rob.T_base_tcp[:1], t[:1]), [0.0])


def test_pair_by_time_with_offset():
    t = np.arange(0, 3.0, 0.002)                 # 500 Hz robot
    rob = series(screw_motion(t), t)
    offset = 0.137
    t_cam = np.arange(0.05, 2.9, 1 / 30)         # camera clock
    cam = series(np.tile(np.eye(4), (len(t_cam), 1, 1)), t_cam,
                 [f"f{i:04d}" for i in range(len(t_cam))], "camera")
    p = pair_by_time(rob, cam, offset_s=offset)
    truth = screw_motion(t_cam + offset)
    ok = t_cam + offset <= t[-1]
    assert p.keep.tolist() == ok.tolist()
    assert np.max(se3.rotation_error_deg(truth[ok], p.T_base_tcp)) < 1e-9
    assert p.robot_index is None and np.allclose(p.t_query_s, t_cam[ok] + offset)
    assert all("after the robot log" in r for r in p.reasons.values())
    assert set(p.reasons) == {cam.names[i] for i in np.flatnonzero(~ok)}
    # another reading of the same robot samples (e.g. inverted) re-interpolates at the same times
    again = p.robot_poses(se3.inv(rob.T_base_tcp), rob.t_s)
    assert np.max(se3.rotation_error_deg(se3.inv(truth[ok]), again)) < 1e-9


def test_pair_by_name_stems_and_trailing_numbers():
    rng = np.random.default_rng(1)
    T = se3.make_T(Rotation.random(6, random_state=1).as_matrix(), rng.normal(size=(6, 3)))
    rob = series(T, names=[f"img_{i}" for i in range(6)])
    order = [3, 0, 5, 1]
    cam = series(T[order] * 1.0, names=[f"IMG_{i}.png" for i in order] + [], kind="camera")
    p = pair_by_name(rob, cam)
    assert p.robot_index.tolist() == order and np.allclose(p.T_base_tcp, T[order])
    assert "2 robot poses have no camera sample" in p.notes[0]
    # doosan: pose_003.txt vs boardpose_003.npz -> by trailing number
    rob2 = series(T, names=[f"pose_{i:03d}" for i in range(6)])
    cam2 = series(T[[4, 2]], names=["boardpose_004", "boardpose_002"], kind="camera")
    p2 = pair_by_name(rob2, cam2)
    assert p2.robot_index.tolist() == [4, 2] and "trailing number" in p2.source
    # a camera sample without a robot pose is dropped with its reason
    cam3 = series(T[[1, 2]], names=["img_1", "img_9"], kind="camera")
    p3 = pair_by_name(rob, cam3)
    assert p3.keep.tolist() == [True, False] and "no robot pose" in p3.reasons["img_9"]
    with pytest.raises(InputError, match="unique"):
        pair_by_name(series(T[:2], names=["a", "A"]), cam3)
    with pytest.raises(InputError, match="names"):
        pair_by_name(series(T), cam3)


def test_pair_by_index_and_default_rule():
    T = np.tile(np.eye(4), (4, 1, 1))
    t = np.arange(4.0)
    assert default_pair_by(series(T, names=list("abcd")), series(T, names=list("abcd")))[0] == "name"
    assert default_pair_by(series(T, t), series(T, t, kind="camera"))[0] == "time"
    assert default_pair_by(series(T, t), series(T, kind="camera"), camera_times=t)[0] == "time"
    assert default_pair_by(series(T, t), series(T, kind="camera"))[0] == "index"
    p = pair(series(T), series(T, kind="camera"))
    assert p.by == "index" and "pair-by index" in p.notes[-1]
    with pytest.raises(InputError, match="as many"):
        pair_by_index(series(T), series(T[:3], kind="camera"))
    with pytest.raises(InputError, match="pair-by"):
        pair(series(T), series(T, kind="camera"), pair_by="closest")


def test_image_times_sidecar_and_names(tmp_path):
    p = tmp_path / "images.csv"
    p.write_text("image,host_time\nimg_0002.png,10.5\nimg_0001.png,10.25\n")
    t, src = read_image_times(p, ["img_0001", "img_0002.png"])
    assert t.tolist() == [10.25, 10.5] and "images.csv" in src
    with pytest.raises(InputError, match="img_0003"):
        read_image_times(p, ["img_0003"])
    p.write_text("image,host_time\nimg_0001.png,abc\n")
    with pytest.raises(InputError, match="line 2"):
        read_image_times(p)
    t, src = image_times_from_names(["frame_1700000000.125.png", "frame_1700000000.250.png"])
    assert np.allclose(t, [1700000000.125, 1700000000.25]) and "pattern" in src
    t, _ = image_times_from_names(["cam_1700000000123456789.jpg"])      # epoch nanoseconds
    assert t[0] == pytest.approx(1700000000.123456789)
    t, _ = image_times_from_names(["a_t=12ms_x.png"], pattern=r"t=(?P<t>\d+)ms", unit="ms")
    assert t[0] == pytest.approx(0.012)
    with pytest.raises(InputError):
        image_times_from_names(["nodigits.png"])


def test_image_times_from_exif(tmp_path):
    from PIL import Image

    from pipeline.associate.pairing import image_times_from_exif
    paths = []
    for k, (stamp, sub) in enumerate([("2026:12:12 08:00:01", "250"), ("2026:12:12 08:00:02", "5")]):
        im = Image.new("RGB", (8, 8))
        exif = Image.Exif()
        ifd = exif.get_ifd(0x8769)
        ifd[36867] = stamp
        ifd[37521] = sub
        ifd[36881] = "+01:00"
        p = tmp_path / f"img{k}.jpg"
        im.save(p, exif=exif)
        paths.append(p)
    t, src = image_times_from_exif(paths)
    assert t[1] - t[0] == pytest.approx(1.25)
    import datetime as dt
    assert t[0] == pytest.approx(dt.datetime(2026, 12, 12, 7, 0, 1, 250000,
                                             tzinfo=dt.timezone.utc).timestamp())
    assert "EXIF" in src
    Image.new("RGB", (8, 8)).save(tmp_path / "plain.jpg")
    with pytest.raises(InputError, match="EXIF"):
        image_times_from_exif([tmp_path / "plain.jpg"])
    (tmp_path / "junk.jpg").write_bytes(b"not an image")
    with pytest.raises(InputError):
        image_times_from_exif([tmp_path / "junk.jpg"])


# ------------------------------------------------------------- setup decisions in calibrate

def test_calibrate_finds_eye_to_hand_without_a_setup(tmp_path):
    """The committed eye-to-hand example, its config without `setup`: calibrate infers the setup
    through the same association stage as solve and lands on the truth."""
    from pathlib import Path

    import yaml

    from cli.main import main

    ex = Path(__file__).resolve().parents[1] / "examples" / "eye_to_hand"
    cfg = yaml.safe_load((ex / "config.yaml").read_text())
    del cfg["setup"]
    for k in ("images", "board", "ground_truth"):
        cfg[k] = str(ex / cfg[k])
    cfg["robot_poses"]["path"] = str(ex / cfg["robot_poses"]["path"])
    cfg["bootstrap"] = {"count": 0, "seed": 0}
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(cfg))
    assert main(["calibrate", str(tmp_path / "config.yaml"), "-o", str(tmp_path / "out"),
                 "--no-report"]) == 0
    res = yaml.safe_load((tmp_path / "out" / "handeye.yaml").read_text())
    assert res["setup"] == "eye-to-hand" and res["name"] == "T_base_cam"
    truth = np.array(yaml.safe_load((ex / "ground_truth.yaml").read_text())["matrix"], float)
    X = np.array(res["transform"]["matrix"], float)
    assert se3.rotation_error_deg(truth, X) < 0.1 and se3.translation_error_mm(truth, X) < 1.0


def test_stated_setup_contradicted_by_a_wide_margin_exits_3_with_both_costs(tmp_path, capsys):
    """Seeded eye-to-hand pairs stated as eye-in-hand with both file directions stated: no reading
    rescues it, so the run stops (exit 3) naming both setups' costs; with the robot direction
    left free the data cannot tell (reading the file inverted swaps the setups) and it solves."""
    from cli.main import main
    from fixtures.scenes import make_scene

    s = make_scene(n=15, seed=4, setup="eye-to-hand", camera_noise_deg=0.05, camera_noise_mm=0.2)
    rows = ["x,y,z,rx,ry,rz"]
    for name, T in (("robot", s.T_base_tcp), ("camera", s.T_cam_board)):
        rv = Rotation.from_matrix(T[:, :3, :3]).as_rotvec()
        text = "\n".join(rows + [",".join(f"{v:.10f}" for v in (*t, *r))
                                 for t, r in zip(T[:, :3, 3], rv)])
        (tmp_path / f"{name}.csv").write_text(text + "\n")
    base = ["solve", "--robot-poses", str(tmp_path / "robot.csv"), "--camera-poses",
            str(tmp_path / "camera.csv"), "--units", "m", "--camera-units", "m", "--rotation",
            "rotvec", "--camera-rotation", "rotvec", "--bootstrap", "0", "--setup", "eye-in-hand"]
    code = main(base + ["--not-inverted", "--camera-not-inverted", "-o", str(tmp_path / "a.yaml")])
    err = capsys.readouterr().err
    assert code == 3, err
    assert "contradicted" in err and "cost_eye-in-hand=" in err and "cost_eye-to-hand=" in err
    assert main(base + ["-o", str(tmp_path / "b.yaml")]) == 0
