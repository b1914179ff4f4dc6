"""OpenCV's hand-eye methods (cv2.calibrateHandEye, cv2.calibrateRobotWorldHandEye) in this
project's frames.

Frames (docs/conventions.md): `T_base_tcp`, `T_cam_board` absolute poses (n, 4, 4); the answer is
X = T_tcp_cam in the eye-in-hand meaning (P = inv(T_base_tcp) for eye-to-hand).  OpenCV's own
names appear only inside the two wrappers.  Units: those of the input (metres in, metres out).
"""

from __future__ import annotations

import numpy as np

from pipeline.core import se3
from pipeline.core.errors import SolveError

OPENCV_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")
OPENCV_MAX_MOTIONS = 500    # cv2.calibrateHandEye forms all pairs of the chained poses: O(n^2)


def chain_poses_from_motions(A, B):
    """Absolute poses whose consecutive motions are A, B (the OpenCV adapter's input).

    T_base_tcp[0] = I, T_base_tcp[k+1] = T_base_tcp[k] @ A_k and T_cam_board[0] = I,
    T_cam_board[k+1] = inv(B_k) @ T_cam_board[k], so that inv(T_base_tcp[k]) @ T_base_tcp[k+1] = A_k
    and T_cam_board[k] @ inv(T_cam_board[k+1]) = B_k (docs/conventions.md with i = k+1, j = k).
    """
    n = len(A)
    P = np.empty((n + 1, 4, 4))
    C = np.empty((n + 1, 4, 4))
    P[0] = C[0] = np.eye(4)
    Binv = se3.inv(B)
    # A running product has no vectorised form in numpy; n is capped (OPENCV_MAX_MOTIONS).
    for k in range(n):
        P[k + 1] = P[k] @ A[k]
        C[k + 1] = Binv[k] @ C[k]
    return P, C


def opencv_hand_eye(T_base_tcp, T_cam_board, method: str) -> np.ndarray:
    """cv2.calibrateHandEye on absolute poses -> X = T_tcp_cam (eye-in-hand meaning; pass
    inv(T_base_tcp) for eye-to-hand).  OpenCV forms every pair i < j itself."""
    import cv2

    flags = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
             "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
             "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
    # OpenCV's names, only here: gripper2base = T_base_tcp, target2cam = T_cam_board,
    # cam2gripper = T_tcp_cam.
    gripper2base = np.asarray(T_base_tcp, dtype=float)
    target2cam = np.asarray(T_cam_board, dtype=float)
    try:
        R_cam2gripper, t_cam2gripper = cv2.calibrateHandEye(
            list(gripper2base[:, :3, :3]), list(gripper2base[:, :3, 3:4]),
            list(target2cam[:, :3, :3]), list(target2cam[:, :3, 3:4]), method=flags[method])
    except cv2.error as exc:
        raise SolveError(f"OpenCV {method} failed: {str(exc).strip().splitlines()[-1]}",
                         {"n_poses": len(gripper2base)}) from None
    R = np.asarray(R_cam2gripper, dtype=float)
    t = np.asarray(t_cam2gripper, dtype=float).reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise SolveError(f"OpenCV {method} returned no finite answer", {"n_poses": len(gripper2base)})
    return se3.make_T(se3.project_to_so3(R), t)


def opencv_robot_world(P, C, method: str):
    """(X, T_world_board) of cv2.calibrateRobotWorldHandEye on validated poses, P the robot side:
    OpenCV's "world2cam" = C, "base2gripper" = inv(P); X = inv(gripper2cam), W = inv(base2world)
    (pipeline.solve.motions.solve_robot_world's names)."""
    import cv2

    flag = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}
    world2cam = C
    base2gripper = se3.inv(P)
    try:
        R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
            list(world2cam[:, :3, :3]), list(world2cam[:, :3, 3:4]),
            list(base2gripper[:, :3, :3]), list(base2gripper[:, :3, 3:4]), method=flag[method])
    except cv2.error as exc:
        raise SolveError(f"OpenCV {method} failed: {str(exc).strip().splitlines()[-1]}",
                         {"n": int(len(P))}) from None
    base2world = se3.make_T(se3.project_to_so3(np.asarray(R_b2w, dtype=float)),
                            np.asarray(t_b2w, dtype=float).reshape(3))
    gripper2cam = se3.make_T(se3.project_to_so3(np.asarray(R_g2c, dtype=float)),
                             np.asarray(t_g2c, dtype=float).reshape(3))
    if not (np.all(np.isfinite(base2world)) and np.all(np.isfinite(gripper2cam))):
        raise SolveError(f"OpenCV {method} returned no finite answer", {"n": int(len(P))})
    return se3.inv(gripper2cam), se3.inv(base2world)
