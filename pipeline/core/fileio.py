"""Files in and out: atomic writes, the YAML form of every product, content hashes.

Every result, configuration, cache entry and image the project writes goes through
`write_bytes_atomic`: the bytes go to a temporary file beside the target, are flushed (and fsynced
where asked), and are renamed over the target; on any error the temporary file is removed and the
target left as it was.  `plain` turns numpy values, dataclasses, enums and paths into YAML-safe
builtins; `dump_yaml` / `read_yaml` write and read them (libyaml where present, floats by repr so
a file round-trips bit for bit).
"""

from __future__ import annotations

import dataclasses
import enum
import errno
import hashlib
import json
import math
import os
import re
from pathlib import Path
from tempfile import mkstemp
from typing import Any

import numpy as np
import yaml

from pipeline.core.errors import OutputError


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> Path:
    """Write `data` to `path` atomically; returns the path.  `fsync=False` for caches, where a
    lost entry after a power cut only costs a recomputation.  Any OS error (a folder in the way,
    no permission, a full disk) is an OutputError naming the path (exit 2); the target is left as
    it was and no temporary file stays behind."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_replace(path, data, fsync)
    except OutputError:
        raise
    except OSError as exc:
        raise output_error(exc, path) from None
    return path


def _write_replace(path: Path, data: bytes, fsync: bool) -> None:
    fd, tmp = mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            _write_all(fh, data, fsync)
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


def _write_all(fh, data: bytes, fsync: bool) -> None:
    """The bytes onto the disk (where a full disk says ENOSPC: tests stand in for it here)."""
    fh.write(data)
    fh.flush()
    if fsync:
        os.fsync(fh.fileno())


# errno -> why an output cannot be written, in words.
_WHY = {errno.EISDIR: "it is a folder, expected a file",
        errno.EACCES: "permission denied", errno.EPERM: "permission denied",
        errno.EROFS: "the file system is read-only", errno.ENOSPC: "no space left on the device",
        errno.EDQUOT: "the disk quota is exceeded", errno.ENAMETOOLONG: "the name is too long"}


def _blocker(path: Path) -> Path | None:
    """The nearest of `path` and its ancestors that exists and is not a folder (a file in the way)."""
    for p in (path, *path.parents):
        if os.path.lexists(p):
            return None if p.is_dir() else p
    return None


def _file_in_the_way(block: Path, path: Path) -> str:
    return "expected a folder, found a file" + ("" if block == path else f" (to write {path})")


def output_error(exc: OSError, path: str | os.PathLike) -> OutputError:
    """The OSError met writing `path` as one line naming the path and why (exit 2)."""
    path = Path(path)
    code = exc.errno
    if code in (errno.EEXIST, errno.ENOTDIR) or (code is None and _blocker(path.parent)):
        block = _blocker(path.parent) or _blocker(path)
        if block is not None:
            return OutputError(_file_in_the_way(block, path), path=str(block), errno=code)
    why = _WHY.get(code) or (exc.strerror or str(exc))
    return OutputError(f"cannot write the output: {why}", path=str(path), errno=code)


def make_dirs(folder: str | os.PathLike) -> Path:
    """`folder` and its parents made where missing; a file in the way, or no permission, is an
    OutputError naming the path (exit 2)."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise output_error(exc, folder) from None
    return folder


def check_output_file(path: str | os.PathLike) -> Path:
    """Before the work starts: `path` can be a file (not a folder, no file among its parents, the
    nearest existing folder writable).  OutputError naming the path otherwise (exit 2)."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"cannot write the output: {_WHY[errno.EISDIR]}", path=str(path),
                          errno=errno.EISDIR)
    block = _blocker(path.parent)
    if block is not None:
        raise OutputError(_file_in_the_way(block, path), path=str(block), errno=errno.ENOTDIR)
    near = next((p for p in path.parents if p.is_dir()), None)
    if near is not None and not os.access(near, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write the output: {_WHY[errno.EACCES]} in {near}",
                          path=str(path), errno=errno.EACCES)
    return path


def write_text_atomic(path: str | os.PathLike, text: str, *, fsync: bool = True) -> Path:
    """UTF-8 text with "\\n" line ends, written atomically (see write_bytes_atomic)."""
    return write_bytes_atomic(path, text.encode("utf-8"), fsync=fsync)


def plain(obj: Any) -> Any:
    """Numpy arrays/scalars, tuples, paths and dataclasses -> YAML-safe builtins, recursively."""
    # Exact builtin types first (most of a result's values): the same answers as the general
    # checks below, without their isinstance chain.
    t = type(obj)
    if t is float:
        return obj if math.isfinite(obj) else None
    if t is str or t is bool or t is int or obj is None:
        return obj
    if t is list or t is tuple:
        return [plain(v) for v in obj]
    if t is dict:
        return {str(k): plain(v) for k, v in obj.items()}
    if t is np.ndarray and obj.dtype.kind in "iub" or (
            t is np.ndarray and obj.dtype.kind == "f" and bool(np.isfinite(obj).all())):
        return obj.tolist()     # builtins all the way down (no NaN or inf to turn into null)
    if isinstance(obj, enum.Enum):
        return plain(obj.value)
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, np.integer)) and not isinstance(obj, bool):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        # YAML has .nan/.inf but many readers choke on them; null says "not available" plainly.
        return v if math.isfinite(v) else None
    if isinstance(obj, np.ndarray):
        return plain(obj.tolist())
    if isinstance(obj, enum.Enum):
        return plain(obj.value)
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set)):
        return [plain(v) for v in obj]
    if hasattr(obj, "tolist"):
        return plain(obj.tolist())
    return str(obj)


# libyaml where present: a result with per-image report data is ~10x faster to read.
SafeLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def dump_yaml(data: dict) -> str:
    return _dump_plain(plain(data))


def _dump_plain(data: dict) -> str:
    """dump_yaml of data that is already plain (skips a second walk over a large document).

    Emitted here rather than through PyYAML's representer, whose per-node dispatch made writing
    a run's files a tenth of a fresh `handeye calibrate`; the layout is PyYAML's block style with
    number lists on one line, and `yaml.load` reads back exactly the data written (floats by their
    repr, strings quoted wherever a plain scalar could read as something else)."""
    lines: list[str] = []
    if isinstance(data, dict):
        _emit_map(data, 0, lines)
    elif isinstance(data, list):
        _emit_seq(data, 0, lines)
    else:
        lines.append(_scalar(data))
    return "\n".join(lines) + "\n" if lines else "{}\n"


_PLAIN_TEXT = re.compile(r"[A-Za-z_][A-Za-z0-9_.+/()-]*(?: [A-Za-z0-9_.+/()-]+)*")
_YAML_WORDS = frozenset({"y", "n", "yes", "no", "on", "off", "true", "false", "null"})


def _text(v: str) -> str:
    # Keys repeat through a document and from one file to the next: each string is judged once.
    out = _TEXTS.get(v)
    if out is None:
        out = _judged_text(v)
        if len(v) <= 64:
            if len(_TEXTS) >= 8192:
                _TEXTS.clear()
            _TEXTS[v] = out
    return out


_TEXTS: dict = {}


def _judged_text(v: str) -> str:
    if _PLAIN_TEXT.fullmatch(v) and v.lower() not in _YAML_WORDS:
        return v
    # JSON's double-quoted strings are YAML's; characters YAML may not hold raw are escaped.
    return _UNSAFE_CHAR.sub(_escape_char, json.dumps(v, ensure_ascii=False))


# Outside these YAML wants an escape: controls, line separators, BOM, and (for libyaml) planes
# beyond the first (the allowed ranges \x20-\x7e \u00a0-\u2027 \u202a-\ud7ff \ue000-\ufefe
# \uff00-\ufffd, written as what lies outside them: the negated class costs ~6 ms to compile).
_UNSAFE_CHAR = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029\ud800-\udfff\ufeff\ufffe\uffff"
                          "\U00010000-\U0010ffff]")


def _escape_char(m) -> str:
    c = ord(m.group())
    return f"\\U{c:08x}" if c > 0xFFFF else f"\\u{c:04x}"


def _scalar(v) -> str:
    t = type(v)
    if t is str:
        return _text(v)
    if t is bool:
        return "true" if v else "false"
    if v is None:
        return "null"
    if t is float:
        text = repr(v)
        if "e" in text and "." not in text:
            mant, exp = text.split("e")
            text = f"{mant}.0e{exp}"
        return text
    if t is int:
        return str(v)
    raise TypeError(f"not plain data: {t.__name__}")


def _flow(v) -> bool:
    return type(v) is list and bool(v) and all(type(x) in (int, float, bool) or x is None for x in v)


def _inline(v) -> str | None:
    """The one-line form of a value, or None where it needs a block of its own."""
    if type(v) is dict:
        return None if v else "{}"
    if type(v) is list:
        if not v:
            return "[]"
        return "[" + ", ".join(_scalar(x) for x in v) + "]" if _flow(v) else None
    return _scalar(v)


def _emit_map(d: dict, indent: int, lines: list[str]) -> None:
    pad = " " * indent
    for k, v in d.items():
        key = _text(k)
        one = _inline(v)
        if one is not None:
            lines.append(f"{pad}{key}: {one}")
        elif type(v) is dict:
            lines.append(f"{pad}{key}:")
            _emit_map(v, indent + 2, lines)
        else:
            lines.append(f"{pad}{key}:")
            _emit_seq(v, indent, lines)


def _emit_seq(items: list, indent: int, lines: list[str]) -> None:
    pad = " " * indent
    for v in items:
        one = _inline(v)
        if one is not None:
            lines.append(f"{pad}- {one}")
            continue
        start = len(lines)
        if type(v) is dict:
            _emit_map(v, indent + 2, lines)
        else:
            _emit_seq(v, indent + 2, lines)
        lines[start] = f"{pad}- " + lines[start][indent + 2:]


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def sha256_path(path) -> str:
    """sha256 of a file, or of a folder's file names and contents (one-pose-per-file folders)."""
    p = Path(path)
    if not p.is_dir():
        return sha256_file(p)
    h = hashlib.sha256()
    for f in sorted(q for q in p.iterdir() if q.is_file()):
        h.update(f.name.encode() + b"\0" + sha256_file(f).encode())
    return h.hexdigest()


MAX_YAML_DEPTH = 64


def _yaml_children(node) -> list:
    if isinstance(node, yaml.MappingNode):
        return [x for kv in node.value for x in kv]
    return list(node.value) if isinstance(node, yaml.SequenceNode) else []


def yaml_expanded_size(node, limit: int) -> tuple[int, int]:
    """(nodes the document has with every alias expanded, its nesting depth), counted over the
    composed graph without expanding it; the count stops once past `limit`.  A recursive alias
    counts as past the limit."""
    sizes: dict[int, int] = {}
    started: set[int] = set()
    stack = [(node, False, 1)]
    depth = 0
    while stack:
        n, done, d = stack.pop()
        if done:
            sizes[id(n)] = 1 + sum(sizes[id(k)] for k in _yaml_children(n))
            if sizes[id(n)] > limit:
                return sizes[id(n)], depth
            continue
        if id(n) in sizes:
            continue
        if id(n) in started:            # an ancestor of itself: `&a [*a]`
            return limit + 1, depth
        started.add(id(n))
        depth = max(depth, d)
        if depth > MAX_YAML_DEPTH:
            return len(sizes), depth
        stack.append((n, True, d))
        stack.extend((k, False, d + 1) for k in _yaml_children(n) if id(k) not in sizes)
    return sizes[id(node)], depth


def _flow_depth(text: str) -> int:
    """The deepest nesting of [ and { in `text` (quotes not parsed: an upper bound), cheaply."""
    import re

    depth = top = 0
    for c in re.sub(r"[^\[\]{}]+", "", text):
        depth = depth + 1 if c in "[{" else max(depth - 1, 0)
        top = max(top, depth)
    return top


def load_yaml_bounded(text: str, path: str | os.PathLike | None = None):
    """`text` parsed with the safe loader, refusing (InputError naming `path`) a document whose
    aliases would expand it far beyond its own size (an anchor bomb: nine lines can stand for 9^9
    values) or that nests deeper than MAX_YAML_DEPTH.  Parser errors propagate as yaml.YAMLError."""
    from pipeline.core.errors import InputError

    where = None if path is None else str(path)
    deep = InputError(f"expected YAML nested at most {MAX_YAML_DEPTH} levels deep", path=where)
    if _flow_depth(text) > MAX_YAML_DEPTH:
        raise deep
    # The pure-Python loader: libyaml's composer recurses in C and crashes the process on a
    # document nested some 10^5 deep; this one raises RecursionError.
    loader = yaml.SafeLoader(text)
    try:
        try:
            node = loader.get_single_node()
        except RecursionError:
            raise deep from None
        if node is None:
            return None
        limit = 2 * len(text) + 100_000
        n, depth = yaml_expanded_size(node, limit)
        if depth > MAX_YAML_DEPTH:
            raise deep
        if n > limit:
            raise InputError(f"expected YAML whose aliases (*name) expand to at most {limit} values, "
                             "found more (an anchor bomb, or a recursive alias)", path=where)
        return loader.construct_document(node)
    finally:
        loader.dispose()


def read_yaml(path: str | os.PathLike):
    """A YAML file read with the safe loader (libyaml where present)."""
    return yaml.load(Path(path).read_text(encoding="utf-8"), Loader=SafeLoader)


def write_yaml(path: str | os.PathLike, data, *, fsync: bool = False) -> Path:
    """`dump_yaml(data)` written atomically (no fsync by default: stage products and caches)."""
    return write_text_atomic(path, dump_yaml(data), fsync=fsync)
