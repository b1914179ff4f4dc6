"""The two hand-eye setups, and the one place that says what each means for the robot side.

Frames (docs/conventions.md): a robot pose is `T_base_tcp`, a board pose `T_cam_board`.
- Eye-in-hand, camera on the robot, unknown `X = T_tcp_cam`:
  `T_base_board = T_base_tcp[i] @ X @ T_cam_board[i]` for every sample i.
- Eye-to-hand, camera fixed, board on the robot, unknown `X = T_base_cam`:
  `T_tcp_board = inv(T_base_tcp[i]) @ X @ T_cam_board[i]`.
Both read `P[i] @ X @ T_cam_board[i] = W` with `P = setup.robot_side(T_base_tcp)`: `T_base_tcp` itself
(eye-in-hand) or its inverse `T_tcp_base` (eye-to-hand), and `W` the constant "world board" pose.
"""

from __future__ import annotations

from enum import Enum

import numpy as np

from pipeline.core import se3
from pipeline.core.errors import InputError


class Setup(str, Enum):
    """Where the camera sits. A `str` enum: `Setup.EYE_IN_HAND == "eye-in-hand"` holds, so the
    value reads and writes as the plain string in files and options."""

    EYE_IN_HAND = "eye-in-hand"
    EYE_TO_HAND = "eye-to-hand"

    def __str__(self) -> str:
        return self.value

    @classmethod
    def parse(cls, value, *, field: str = "setup", path: str | None = None) -> "Setup":
        """`"eye-in-hand"` / `"eye-to-hand"` (or a Setup) -> Setup; anything else InputError."""
        if isinstance(value, cls):
            return value
        try:
            return cls(str(value))
        except ValueError:
            raise InputError(f"expected one of {', '.join(s.value for s in cls)}, got {value!r}",
                             path=path, field=field) from None

    @property
    def unknown_name(self) -> str:
        """The unknown X: "T_tcp_cam" (eye-in-hand) or "T_base_cam" (eye-to-hand)."""
        return "T_tcp_cam" if self is Setup.EYE_IN_HAND else "T_base_cam"

    @property
    def world_name(self) -> str:
        """The constant pose the chain closes on: "T_base_board" or "T_tcp_board"."""
        return "T_base_board" if self is Setup.EYE_IN_HAND else "T_tcp_board"

    def robot_side(self, T_base_tcp: np.ndarray) -> np.ndarray:
        """P with `P[i] @ X @ T_cam_board[i]` constant: T_base_tcp, or its inverse (eye-to-hand)."""
        T = np.asarray(T_base_tcp, dtype=float)
        return T if self is Setup.EYE_IN_HAND else se3.inv(T)

