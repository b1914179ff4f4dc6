"""Board definitions and dataset paths shared by the board and detection tests."""

from pathlib import Path

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"

CHARUCO = {"type": "charuco", "dictionary": "DICT_4X4_50", "squares_x": 7, "squares_y": 5,
           "square_length_m": 0.03, "marker_length_m": 0.022}
CHESS = {"type": "chessboard", "squares_x": 9, "squares_y": 7, "square_length_m": 0.0285}
GRID = {"type": "aruco-grid", "dictionary": "DICT_5X5_100", "squares_x": 4, "squares_y": 3,
        "marker_length_m": 0.04, "marker_separation_m": 0.01}
SINGLE = {"type": "aruco", "dictionary": "DICT_6X6_250", "marker_length_m": 0.05, "marker_id": 7}
