"""handeye: hand-eye calibration stages, importable as a library.

Frames and units (../shared/spec/conventions.md): `T_a_b` maps points from frame b into frame a,
float64 4x4, metres and radians inside the program.
"""

__version__ = "0.1.0"
