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
import math
import os
import re
from pathlib import Path
from tempfile import mkstemp
from typing import Any

import numpy as np
import yaml

from pipeline.core.errors import InputError, OutputError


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
        return _plain_array(obj)
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _plain_item(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set)):
        return [_plain_item(v) for v in obj]
    if hasattr(obj, "tolist"):
        return plain(obj.tolist())
    return str(obj)


_LEAVES = frozenset((str, int, bool, type(None)))


def _plain_item(v: Any) -> Any:
    """`plain` of a container's item, builtin leaves without the full dispatch (a result's
    per-sample rows and speed traces are thousands of them)."""
    t = type(v)
    if t in _LEAVES:
        return v
    if t is float:
        return v if math.isfinite(v) else None
    return plain(v)


def _plain_array(a: np.ndarray) -> Any:
    """`plain` of an array: numbers converted whole by numpy's `tolist` (a result's per-sample
    poses are tens of thousands of them), non-finite floats as None; other dtypes element-wise."""
    if a.dtype.kind in "biu":
        return a.tolist()
    if a.dtype.kind == "f":
        finite = np.isfinite(a)
        return a.tolist() if finite.all() else np.where(finite, a.astype(object), None).tolist()
    return plain(a.tolist())


# libyaml where present: a result with per-image report data is several times faster to read.
SafeLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class Dumper(getattr(yaml, "CSafeDumper", yaml.SafeDumper)):
    """PyYAML's safe dumper laid out for reading: block style, with a list of numbers (a matrix
    row, a quaternion) on one line."""


def _represent_list(dumper: Dumper, items: list):
    numbers = bool(items) and all(type(x) in (int, float, bool) or x is None for x in items)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", items, flow_style=numbers)


def _represent_str(dumper: Dumper, text: str):
    # Double quotes where a quote or a line break is in the text: "view's", not 'view''s'.
    style = '"' if any(c in text for c in "'\n\x85\u2028\u2029") else None
    return dumper.represent_scalar("tag:yaml.org,2002:str", text, style=style)


Dumper.add_representer(list, _represent_list)
Dumper.add_representer(str, _represent_str)


def dump_yaml(data) -> str:
    """`plain(data)` as YAML text, keys in the order given; `yaml.load` reads back exactly the data
    written (PyYAML writes floats by their repr)."""
    return yaml.dump(plain(data), Dumper=Dumper, sort_keys=False, default_flow_style=False,
                     allow_unicode=True, width=1 << 30)    # a line per entry: no wrapping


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
    depth = top = 0
    for c in re.sub(r"[^\[\]{}]+", "", text):
        depth = depth + 1 if c in "[{" else max(depth - 1, 0)
        top = max(top, depth)
    return top


def load_yaml_bounded(text: str, path: str | os.PathLike | None = None):
    """`text` parsed with the safe loader, refusing (InputError naming `path`) a document whose
    aliases would expand it far beyond its own size (an anchor bomb: nine lines can stand for 9^9
    values) or that nests deeper than MAX_YAML_DEPTH.  Parser errors propagate as yaml.YAMLError."""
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
