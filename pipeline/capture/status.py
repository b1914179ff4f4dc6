"""What a capture shows while it runs: the arm's safety state, the spread of the poses taken so far
(and what to add next), the status line, and the share of controller ticks recorded.

Frames and units (docs/conventions.md): poses are `T_base_tcp` (4x4, metres); relative motions
`inv(T_base_tcp[j]) @ T_base_tcp[i]` are in the tcp frame; angles in the results are degrees,
spans in millimetres, rates in Hz, times in seconds.

Pure core, no I/O: `safety_state`, `pose_diversity` (a `PoseDiversity`), `CaptureStatus` +
`format_status`, `fraction_present`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.motion import robot_motions
from pipeline.core.se3 import so3_log

# safety_status_bits (UR RTDE guide): which bits pause the capture.
_SAFETY_BITS = [(5, "emergency_stop"), (6, "emergency_stop"), (7, "emergency_stop"),
                (2, "protective_stop"), (4, "safeguard_stop"), (8, "violation"), (9, "fault")]


def safety_state(bits: int) -> str:
    """safety_status_bits -> 'normal' or the reason the arm is stopped."""
    bits = int(bits)
    for bit, name in _SAFETY_BITS:
        if bits & (1 << bit):
            return name
    return "normal"


_TOOL_AXES = {"x": np.array([1.0, 0, 0]), "y": np.array([0, 1.0, 0]), "z": np.array([0, 0, 1.0])}


@dataclass(frozen=True)
class PoseDiversity:
    """The spread of the poses taken so far: `n` poses, the largest relative rotation (deg) and
    translation extent (mm), how strongly each rotation direction is excited (deg, strongest
    first), and what to add next."""

    n: int
    suggestion: str
    rot_span_deg: float = 0.0
    trans_span_mm: float = 0.0
    axis_strength_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)


def pose_diversity(T_base_tcp: np.ndarray) -> PoseDiversity:
    """Spread of the captured poses and what to add next so AX=XB becomes well determined.

    Rotation axes of all relative motions (tcp frame) build `M = sum angle^2 axis axis^T`; its
    eigenvalues say how well each rotation direction is excited. Two independent axes determine X;
    the weakest direction is what to rotate about next."""
    T = np.asarray(T_base_tcp, dtype=float).reshape(-1, 4, 4)
    n = len(T)
    if n < 2:
        return PoseDiversity(n, "take a first frame" if n == 0 else
                             "move to a new pose, rotated >= 20 deg")
    A = robot_motions(T, np.stack(np.triu_indices(n, 1), axis=1))    # inv(T[j]) @ T[i], i < j
    r = so3_log(A[:, :3, :3])
    ang = np.linalg.norm(r, axis=1)
    M = np.einsum("ki,kj->ij", r, r) / len(r)
    w, V = np.linalg.eigh(M)
    pos = T[:, :3, 3]
    rot_span_deg = float(np.degrees(ang.max()))
    strong = np.degrees(np.sqrt(np.maximum(w, 0.0)))
    if rot_span_deg < 10.0:
        suggestion = "rotate the tool more: all poses within 10 deg of each other"
    elif strong[1] < 0.2 * strong[2]:
        # Rotations so far share one axis: turn about the tool axis most perpendicular to it.
        name = min(_TOOL_AXES, key=lambda k: abs(float(V[:, 2] @ _TOOL_AXES[k])))
        suggestion = f"tilt about the tool {name} axis (rotations so far share one axis)"
    elif strong[0] < 0.2 * strong[2]:
        name = max(_TOOL_AXES, key=lambda k: abs(float(V[:, 0] @ _TOOL_AXES[k])))
        suggestion = f"add a rotation about the tool {name} axis"
    elif n < 10:
        suggestion = f"good spread; {10 - n} more poses recommended"
    else:
        suggestion = "enough poses for a calibration"
    return PoseDiversity(n, suggestion, rot_span_deg, float(np.ptp(pos, axis=0).max() * 1e3),
                         tuple(float(np.degrees(np.sqrt(max(x, 0.0)))) for x in w[::-1]))


@dataclass(frozen=True)
class CaptureStatus:
    """One status line's content."""

    elapsed_s: float
    samples: int
    frames: int
    link: str           # connecting | ok | stalled | lost
    safety: str
    rate_hz: float
    still_for_s: float
    diversity: PoseDiversity
    segment: int


def format_status(s: CaptureStatus) -> str:
    d = s.diversity
    return (f"[{s.elapsed_s:6.1f}s] link {s.link:<7} {s.rate_hz:5.0f} Hz  samples {s.samples:>7}  "
            f"frames {s.frames:>3}  safety {s.safety}  still {s.still_for_s:4.1f}s  "
            f"rot span {d.rot_span_deg:5.1f} deg  trans span {d.trans_span_mm:5.0f} mm"
            f"  next: {d.suggestion}")


def fraction_present(timestamps, rate_hz: float) -> float:
    """Share of the controller ticks between the first and the last timestamp that are present."""
    ts = np.asarray(timestamps, dtype=float)
    if len(ts) < 2:
        return float(len(ts))
    k = np.unique(np.round(ts * rate_hz).astype(np.int64))
    return float(len(k) / (k[-1] - k[0] + 1))
