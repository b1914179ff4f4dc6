# eye_to_hand: rendered by examples/make_examples.py (pipeline.simulate), ground truth in
# ground_truth.yaml. Run: handeye calibrate examples/eye_to_hand/config.yaml -o out/eye_to_hand
name: eye_to_hand
setup: eye-to-hand
images: images/
board: board.yaml
# camera: camera.yaml   # the true intrinsics; left out so they are estimated
robot_poses: {path: robot.csv, units: m, rotation: rotvec, inverted: false, time_column: null}
image_times: null
pair_by: name
# Kronecker, not the default new-mean: on these well-spread clouds the new mean either
# refuses (nearly isotropic rotation covariance, eye-in-hand) or carries its documented
# translation bias, which grows with the motions' translations (tens of mm eye-to-hand).
# Run with --method new-mean to see the consensus table and the verdict flag it.
method: kronecker
ground_truth: ground_truth.yaml
bootstrap: {count: 200, seed: 0}
