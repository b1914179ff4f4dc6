"""Image files: listing a folder, checking an entry before it is opened, reading and hashing the
bytes, sniffing PNG/JPEG/TIFF/BMP headers (signature, end marker, declared size) and decoding.

Units: sizes as (width, height) in pixels; file sizes in bytes; hashes are sha256 hex digests of
the file bytes.  Failures come back as a `Reason` (pipeline.core.reasons: unreadable, not-a-file,
too-large), never as exceptions, so one bad file does not end a run over a folder.
"""

from __future__ import annotations

import errno
import hashlib
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from pipeline.core.errors import InputError
from pipeline.core.fileio import sha256_file
from pipeline.core.reasons import Reason

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
# Bounds on one photo, checked before it is read (file size) and before it is decoded (the pixel
# count its header declares): 2^28 pixels is a 16k x 16k sensor, beyond any calibration camera,
# and under 1 GB decoded as 8-bit colour.
MAX_IMAGE_PIXELS = 1 << 28
MAX_IMAGE_BYTES = 1 << 30
# OpenCV's own decoder limit, the same bound (read when cv2 is first imported in this process).
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(MAX_IMAGE_PIXELS))

_SIGNATURES = {
    b"\x89PNG\r\n\x1a\n": "png", b"\xff\xd8\xff": "jpeg", b"II*\x00": "tiff", b"MM\x00*": "tiff",
    b"BM": "bmp",
}


def _sniff(data: bytes) -> str | None:
    for sig, kind in _SIGNATURES.items():
        if data.startswith(sig):
            return kind
    return None


def _truncated(data: bytes, kind: str) -> bool:
    if kind == "png":
        return b"IEND" not in data[-64:]
    if kind == "jpeg":
        return b"\xff\xd9" not in data[-64:]
    return False


def _jpeg_size(data: bytes):
    """(width, height) from the first JPEG start-of-frame marker, or None."""
    i = 2
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
            i += 1 if marker == 0xFF else 2
            continue
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
        i += 2 + seg
    return None


def _tiff_size(data: bytes):
    """(width, height) from tags 256/257 of the first TIFF directory, or None."""
    end = "little" if data[:2] == b"II" else "big"
    u = lambda a, n: int.from_bytes(data[a:a + n], end)  # noqa: E731
    ifd = u(4, 4)
    if ifd + 2 > len(data):
        return None
    got = {}
    for k in range(min(u(ifd, 2), 4096)):
        e = ifd + 2 + 12 * k
        if e + 12 > len(data):
            break
        tag, typ = u(e, 2), u(e + 2, 2)
        if tag in (256, 257):
            got[tag] = u(e + 8, 2) if typ == 3 else u(e + 8, 4)
    return (got[256], got[257]) if len(got) == 2 else None


def header_size(data: bytes, kind: str):
    """(width, height) the file's header declares, read without decoding, or None if it says none."""
    if kind == "png":
        ok = len(data) >= 24 and data[12:16] == b"IHDR"
        return (int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")) if ok else None
    if kind == "bmp":
        if len(data) < 26:
            return None
        return (abs(int.from_bytes(data[18:22], "little", signed=True)),
                abs(int.from_bytes(data[22:26], "little", signed=True)))
    return _jpeg_size(data) if kind == "jpeg" else _tiff_size(data)


def _too_large(data: bytes, kind: str) -> Reason | None:
    """Reason `too-large` when the header declares more than MAX_IMAGE_PIXELS (before decoding:
    a 100000 x 100000 header in a 100-byte file would otherwise ask for 30 GB)."""
    size = header_size(data, kind)
    if size is None or size[0] * size[1] <= MAX_IMAGE_PIXELS:
        return None
    w, h = size
    return Reason("too-large", f"the {kind.upper()} header declares {w}x{h} pixels "
                               f"({w * h / 1e6:.0f} MP), over the limit of {MAX_IMAGE_PIXELS / 1e6:.0f} MP")


def decode_image(data: bytes, name: str = "", grey: bool = False):
    """(image array, None) or (None, Reason with code `unreadable`, or `too-large` when the header
    declares more than MAX_IMAGE_PIXELS) for the bytes of one file.

    Decoded as stored (bit depth kept, EXIF orientation not applied), so corners are in the
    sensor's own pixel grid, the one the intrinsics describe. `grey=True` lets the decoder produce
    the grey image directly (cheaper than decoding colour and converting)."""
    import cv2   # here only: listing, checking and hashing files need no decoder

    if len(data) == 0:
        return None, Reason("unreadable", "empty file (0 bytes)")
    kind = _sniff(data)
    if kind is None:
        return None, Reason("unreadable", "not an image (no PNG/JPEG/TIFF/BMP signature)")
    if _truncated(data, kind):
        return None, Reason("unreadable", f"truncated {kind.upper()} file (no end marker; {len(data)} bytes)")
    big = _too_large(data, kind)
    if big is not None:
        return None, big
    flags = (cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_IGNORE_ORIENTATION) if grey \
        else cv2.IMREAD_UNCHANGED
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except (cv2.error, MemoryError):
        img = None
    if img is None or img.size == 0:
        return None, Reason("unreadable", f"unreadable {kind.upper()} file (corrupt; OpenCV cannot decode it)")
    return img, None


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@dataclass(frozen=True)
class KnownHash:
    """A file's sha256 as a caller hashed it, with the size and modification time it had then
    (`known_hash`): detection takes the hash instead of computing it again while both still hold,
    so the hash a stage key was made from is the one detection records."""

    sha256: str
    size_bytes: int
    mtime_ns: int

    def matches(self, st: os.stat_result | None) -> bool:
        return st is not None and st.st_size == self.size_bytes and st.st_mtime_ns == self.mtime_ns


def known_hash(path: str | os.PathLike) -> "KnownHash | Reason":
    """The sha256 of a regular image file with the stat it was taken under, or the Reason the
    entry is no readable image file (never opened when it is not a regular file: a FIFO would
    block).  The stat is taken before the bytes are read and checked again after: a file that
    changed meanwhile is hashed again."""
    why = entry_reason(path)
    if why is not None:
        return why
    try:
        for _ in range(3):
            st = os.stat(path)
            sha = sha256_file(path)
            again = os.stat(path)
            if (again.st_size, again.st_mtime_ns) == (st.st_size, st.st_mtime_ns):
                return KnownHash(sha, st.st_size, st.st_mtime_ns)
        return KnownHash(sha, -1, -1)      # still changing: a hash that detection will not take
    except OSError as exc:
        return unreadable_reason(exc)


def known_hashes(paths: Iterable[Path]) -> dict:
    """{file name: `known_hash`} of every path."""
    return {p.name: known_hash(p) for p in paths}


def unreadable_reason(exc: OSError) -> Reason:
    return Reason("unreadable", f"unreadable file ({exc.strerror or exc})")


_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a named pipe (FIFO)"),
          (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"))


def _not_a_file(mode: int) -> Reason | None:
    if stat.S_ISREG(mode):
        return None
    what = next((w for test, w in _KINDS if test(mode)), "not a regular file")
    return Reason("not-a-file", f"{what}, not an image file")


def entry_reason(path: str | os.PathLike) -> Reason | None:
    """Why a folder entry with an image's name cannot be read as one (a dangling or looping link,
    a folder, a FIFO, a device, a file over MAX_IMAGE_BYTES), or None for a regular file.  Only
    stat calls: never opens the entry (a FIFO would block)."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        if p.is_symlink():
            if exc.errno == errno.ELOOP:
                return Reason("not-a-file", "a symbolic link loop")
            try:
                target = os.readlink(p)
            except OSError:
                target = "?"
            return Reason("not-a-file", f"a dangling symbolic link (to '{target}')")
        return unreadable_reason(exc)
    return _not_a_file(st.st_mode) or _over_size(st.st_size)


def _over_size(size: int) -> Reason | None:
    if size <= MAX_IMAGE_BYTES:
        return None
    return Reason("too-large", f"{size / 2**20:.0f} MiB, over the limit of "
                               f"{MAX_IMAGE_BYTES / 2**20:.0f} MiB for one image file")


def read_file_bytes(path: str | os.PathLike) -> tuple[bytes | None, Reason | None]:
    """(the bytes of one image file, None), or (None, Reason) for an entry that is no regular file
    or is too large, or an OS error.  Opened without blocking (a FIFO is refused, not waited on)."""
    data, why, _ = read_file_and_stat(path)
    return data, why


def read_file_and_stat(path: str | os.PathLike):
    """read_file_bytes, and the stat of the open file the bytes came from (None on failure)."""
    p = Path(path)
    why = entry_reason(p)
    if why is not None:
        return None, why, None
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        return None, entry_reason(p) or unreadable_reason(exc), None
    try:
        st = os.fstat(fd)           # the entry may have been swapped since the stat above
        why = _not_a_file(st.st_mode) or _over_size(st.st_size)
        if why is not None:
            return None, why, None
        with os.fdopen(fd, "rb", closefd=False) as fh:
            return fh.read(), None, st
    except OSError as exc:
        return None, unreadable_reason(exc), None
    finally:
        os.close(fd)


def read_image(path: str | os.PathLike, grey: bool = False):
    """(image array, None) or (None, Reason) for one file: read_file_bytes, then decode_image."""
    data, why = read_file_bytes(path)
    return (None, why) if data is None else decode_image(data, Path(path).name, grey=grey)


def list_images(folder: str | os.PathLike) -> tuple[list[Path], list[Path]]:
    """(entries with an image's extension, other non-hidden files), each sorted by name.

    The first list holds every entry named like an image, also those that are no regular file (a
    folder `x.png`, a FIFO, a dangling or looping link): detection gives each its Reason
    (`entry_reason`) instead of letting it vanish.  Only names and stat calls: nothing is opened."""
    f = Path(folder)
    if not f.exists():
        raise InputError("folder not found (expected a folder of images)", path=str(f))
    if not f.is_dir():
        raise InputError("not a folder (expected a folder of images)", path=str(f))
    images, others = [], []
    try:
        entries = sorted(f.iterdir(), key=lambda q: q.name)
    except OSError as exc:
        raise InputError(f"cannot list the folder ({exc.strerror or exc})", path=str(f)) from None
    for p in entries:
        if p.name.startswith("."):
            continue
        if p.suffix.lower() in IMAGE_EXTENSIONS:
            images.append(p)
        elif p.is_file():
            others.append(p)
    return images, others

