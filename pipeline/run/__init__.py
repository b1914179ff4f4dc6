"""The staged pipeline every command runs (the packages around it: the README's Layout section):

- `config`: the calibration config, validated into one frozen `CalibrationConfig` and sliced into
  each stage's options (`StageOptions`); `schema` is the small schema engine it uses;
- `inputs`: robot poses, and the camera side (images -> detections -> intrinsics -> board poses,
  a camera pose file, or a ROS bag through pipeline.bags);
- `pairs`: pairing, conventions and setup, clock offset (`Offset`), filters -> `Association`;
- `calibration`: the spine itself, `run_calibration` (solve, then `trust`: uncertainty, chain
  reprojection, verdict; then `outputs`: result and report), with `cache`, the stage runner;
- `batch`: many configs, one summary.
"""
