"""Atomic file writes: a reader sees the old file or the new one, never half of one.

Every result, configuration, cache entry and image the project writes goes through here: the
bytes go to a temporary file beside the target, are flushed (and fsynced where asked), and are
renamed over the target; on any error the temporary file is removed and the target left as it was.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> Path:
    """Write `data` to `path` atomically; returns the path.  `fsync=False` for caches, where a
    lost entry after a power cut only costs a recomputation."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        # mkstemp creates 0600; these are ordinary files, so honour the umask as open() does.
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def write_text_atomic(path: str | os.PathLike, text: str, *, fsync: bool = True) -> Path:
    """UTF-8 text with "\\n" line ends, written atomically (see write_bytes_atomic)."""
    return write_bytes_atomic(path, text.encode("utf-8"), fsync=fsync)
