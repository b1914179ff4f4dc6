"""The staged pipeline every command runs (docs/README.md has the map):

- `config`: the calibration config, validated into one frozen `CalibrationConfig` (`schema` is
  the small schema engine it uses);
- `inputs`: robot poses, and the camera side (images -> detections -> intrinsics -> board poses,
  or a camera pose file);
- `pairs`: pairing, conventions and setup, clock offset, filters -> `Association`;
- `calibration`: the spine itself, `run_calibration` (solve, then `trust`: uncertainty, chain
  reprojection, verdict; then `outputs`: result and report), with `cache`, the stage runner;
- `batch`: many configs, one summary.
"""
