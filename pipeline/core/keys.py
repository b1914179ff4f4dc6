"""Stage keys: the sha256 of what a stage depends on, so a stage is reused only while they hold."""

from __future__ import annotations

import hashlib
import json

from pipeline.core.fileio import plain


def stage_key(*parts) -> str:
    """sha256 of the parts (any plain data: hashes, option dataclasses, earlier stages' keys)."""
    return hashlib.sha256(json.dumps(plain(list(parts)), sort_keys=True).encode()).hexdigest()
