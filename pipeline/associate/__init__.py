"""Camera samples matched to robot poses: pairing by index, name or time, the clock offset, and the filters (duplicates, motion, pair integrity)."""
