"""How far to trust X: bootstrap uncertainty, per-sample influence and the verdict."""
