"""Regenerate the committed rendered examples, deterministically (same seed, same bytes).

    python examples/make_examples.py            # writes examples/eye_in_hand and examples/eye_to_hand

Each example is a `handeye simulate --render` data set (pipeline.sim.simulate.simulate_dataset) kept
small for the repository: 16 views at 800x500, re-encoded as high-quality JPEG (quality 95), the
intrinsics left to be estimated from the photos (camera.yaml holds the true ones for comparison),
with ground_truth.yaml and config.yaml beside them.  `examples/real/` holds hand-written configs
for the data sets in ../shared/datasets and is not touched here.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))

EXAMPLES = {
    "eye_in_hand": {"setup": "eye-in-hand", "seed": 11, "n": 16},
    "eye_to_hand": {"setup": "eye-to-hand", "seed": 12, "n": 16},
}
WIDTH, HEIGHT = 800, 500
JPEG_QUALITY = 95


def _to_jpeg(folder: Path) -> None:
    import cv2

    for png in sorted(folder.glob("*.png")):
        img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), JPEG_QUALITY])
        if not ok:
            raise RuntimeError(f"cannot encode {png}")
        png.with_suffix(".jpg").write_bytes(buf.tobytes())
        png.unlink()


def _config_text(setup: str, title: str) -> str:
    return (f"# {title}: rendered by examples/make_examples.py (pipeline.simulate), ground truth in\n"
            f"# ground_truth.yaml. Run: handeye calibrate examples/{title}/config.yaml -o out/{title}\n"
            f"name: {title}\n"
            f"setup: {setup}\n"
            f"images: images/\n"
            f"board: board.yaml\n"
            f"# camera: camera.yaml   # the true intrinsics; left out so they are estimated\n"
            f"robot_poses: {{path: robot.csv, units: m, rotation: rotvec, inverted: false, "
            f"time_column: null}}\n"
            f"image_times: null\n"
            f"pair_by: name\n"
            f"# No `method:` key: the default solver path, the new mean polished on the pose chains; where its\n"
            f"# closed form cannot determine X (a nearly isotropic rotation cloud, as in the eye-in-hand set)\n"
            f"# the polish starts from Kronecker instead and the result says so.\n"
            f"ground_truth: ground_truth.yaml\n"
            f"bootstrap: {{count: 200, seed: 0}}\n")


def make(name: str, setup: str, seed: int, n: int, root: Path = HERE) -> Path:
    from pipeline.sim.simulate import default_camera, simulate_dataset

    out = root / name
    if out.exists():
        shutil.rmtree(out)
    simulate_dataset(out, seed=seed, setup=setup, n=n, render=True,
                     camera=default_camera(WIDTH, HEIGHT), config_camera=False)
    _to_jpeg(out / "images")
    (out / "config.yaml").write_text(_config_text(setup, name), encoding="utf-8")
    return out


def main(argv=None) -> int:
    names = list(argv if argv is not None else sys.argv[1:]) or list(EXAMPLES)
    for name in names:
        spec = EXAMPLES[name]
        out = make(name, spec["setup"], spec["seed"], spec["n"])
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        print(f"{out}: {size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
