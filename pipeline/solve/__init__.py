"""AX = XB: the new mean, the Batch family, Kronecker and OpenCV's methods, on motions or on pose pairs.

`axxb` solves from motions (robot `A`, camera `B`) with the means of `means` and OpenCV's methods
in `opencv`; `motions` from paired poses (`T_base_tcp`, `T_cam_board`), with the chain polish and
the observability figures; `robust` the consensus over samples, `scale` a free camera scale.  The common names are
re-exported here: `from pipeline.solve import new_mean, solve_axxb, solve_poses`.
"""

from pipeline.solve.axxb import BATCH_FAMILY, METHODS, OPENCV_METHODS, solve_axxb  # noqa: F401
from pipeline.solve.means import batch_mean, new_mean  # noqa: F401
from pipeline.solve.motions import ROBOT_WORLD_METHODS, HandEyeSolution, solve_poses  # noqa: F401
