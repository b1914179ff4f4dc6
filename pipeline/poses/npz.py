"""NumPy `.npz` pose files: a 4x4 array (`T`, `T_cam_board`, `poses`, ...) or OpenCV's rvec/tvec
arrays.  Returns a `RawPoses` in file units and file direction.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from pipeline.poses.raw import (MAX_POSE_FILE_BYTES, RawPoses, check_last_row, check_size, fail,
                                finite_array, item_places)


def _npz_unpacked_bytes(path: Path) -> int:
    """The archive's members' sizes unpacked, from its directory (0 if it is no zip: np.load says)."""
    try:
        with zipfile.ZipFile(path) as z:
            return sum(i.file_size for i in z.infolist())
    except (zipfile.BadZipFile, OSError, ValueError, EOFError):
        return 0


def parse_npz(path: Path) -> RawPoses:
    try:
        check_size(path, path.stat().st_size, MAX_POSE_FILE_BYTES, "an .npz archive")
    except OSError as exc:
        fail(f"cannot read the file ({exc.strerror or exc})", path)
    check_size(path, _npz_unpacked_bytes(path), MAX_POSE_FILE_BYTES, "an .npz archive (unpacked)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k.lower(): np.asarray(z[k]) for k in z.files}
    except Exception as exc:  # numpy/zipfile raise many types on corrupt archives
        fail(f"expected a NumPy .npz archive ({type(exc).__name__}: {str(exc)[:60]})", path)
    for k in ("t", "t_cam_board", "t_base_tcp", "poses", "matrix", "matrices", "transform", "pose"):
        if k in arrays and arrays[k].shape[-2:] == (4, 4) and arrays[k].dtype.kind in "fiu":
            M = finite_array(arrays[k].reshape(-1, 4, 4), path, None, k)
            check_last_row(path, M, item_places(len(M)))
            return RawPoses("npz-matrix", M[:, :3, 3], M[:, :3, :3], "matrix", item_places(len(M)),
                            (k,), "matrix", True)
    rk = next((k for k in ("rvec", "rvecs", "rotvec", "r") if k in arrays), None)
    tk = next((k for k in ("tvec", "tvecs", "t_m", "tvec_m", "t") if k in arrays), None)
    if rk is None or tk is None:
        fail(f"expected arrays rvec and tvec (or a 4x4 array 'T'), found {sorted(arrays)}", path)
    for k in (rk, tk):
        if arrays[k].dtype.kind not in "fiu" or arrays[k].size % 3 or arrays[k].size == 0:
            fail(f"expected a multiple of 3 numbers, got shape {arrays[k].shape}", path, None, k)
    r = finite_array(arrays[rk].reshape(-1, 3), path, None, rk)
    t = finite_array(arrays[tk].reshape(-1, 3), path, None, tk)
    if len(r) != len(t):
        fail(f"expected as many rvecs as tvecs, got {len(r)} and {len(t)}", path)
    # OpenCV's rvec is a rotation vector by definition.
    return RawPoses("npz-rvec-tvec", t, r, "angles", item_places(len(r)), (rk,), "rotvec", True)


