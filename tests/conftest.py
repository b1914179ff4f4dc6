"""Shared test set-up: the repository root on sys.path, so tests import `fixtures` (the project's
own test data and the simulated UR controller) as they import `pipeline` and `cli`."""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
