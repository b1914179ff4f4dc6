"""Images to board observations: board specs, detection, camera intrinsics, board poses (T_cam_board)."""
