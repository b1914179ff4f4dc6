"""The user documentation keeps its promises: every board example in docs/boards.md loads, every
pose-file example in docs/pose-formats.md reads to the number of poses it states, and the index
lists every page.

Fenced blocks are marked in their info string (the text after the opening fence, of which a
markdown viewer shows only the first word):

    ```<language> [<file name>] [key=value ...] [flag ...]

- `<file name>` (the second word, when it contains a dot or a slash): the block is that file's
  content.  Blocks are written, in page order, into one temporary folder per test, so a later
  block can use the files of earlier ones (a board's custom dictionary, a folder of one-pose files).
- `poses=N` (pose-formats.md): read the file (or the path given by `read=`) with
  `pipeline.poses.readers.read_poses` and expect N poses.  `kind=robot|camera` (default robot),
  `units=`, `rotation=`, `inverted=true|false`, `time_column=` are passed to the reader.
- `exec` (a python block): run the block in the temporary folder first (it writes a binary file).
- Every `yaml` block of boards.md without a file name is a complete board file for
  `pipeline.images.board.load_board`.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"

_FENCE = re.compile(r"^```([^\n`]*)\n(.*?)^```[ \t]*$", re.M | re.S)


class Block:
    def __init__(self, index: int, info: str, text: str):
        words = info.split()
        self.index = index
        self.lang = words[0] if words else ""
        rest = words[1:]
        self.filename = None
        if rest and "=" not in rest[0] and ("." in rest[0] or "/" in rest[0]):
            self.filename = rest.pop(0)
        self.opts = dict(w.split("=", 1) for w in rest if "=" in w)
        self.flags = {w for w in rest if "=" not in w}
        self.text = text

    @property
    def label(self) -> str:
        return f"{self.index}:{self.filename or self.lang}"


def blocks(page: str) -> list[Block]:
    text = (DOCS / page).read_text(encoding="utf-8")
    return [Block(k, m.group(1).strip(), m.group(2)) for k, m in enumerate(_FENCE.finditer(text))]


def _materialise(upto: list[Block], folder: Path) -> None:
    """Write every named block of `upto` into `folder`, running `exec` blocks there."""
    for b in upto:
        if b.filename is None:
            continue
        path = folder / b.filename
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(b.text, encoding="utf-8")
        if "exec" in b.flags:
            here = os.getcwd()
            try:
                os.chdir(folder)
                exec(compile(b.text, str(path), "exec"), {"__name__": "__docs__"})
            finally:
                os.chdir(here)


# ------------------------------------------------------------------------------------- boards

BOARD_BLOCKS = [b for b in blocks("boards.md") if b.lang == "yaml" and b.filename is None]


@pytest.mark.parametrize("block", BOARD_BLOCKS, ids=lambda b: b.label)
def test_docs_board_example_loads(block, tmp_path):
    from pipeline.images.board import BoardSpec, load_board

    everything = blocks("boards.md")
    _materialise(everything, tmp_path)     # a custom dictionary may sit anywhere on the page
    path = tmp_path / f"board_{block.index}.yaml"
    path.write_text(block.text, encoding="utf-8")
    spec = load_board(path)
    assert isinstance(spec, BoardSpec)


def test_docs_boards_show_every_board_type(tmp_path):
    from pipeline.images.board import BOARD_TYPES, load_board

    _materialise(blocks("boards.md"), tmp_path)
    seen = set()
    for b in BOARD_BLOCKS:
        path = tmp_path / f"board_{b.index}.yaml"
        path.write_text(b.text, encoding="utf-8")
        seen.add(load_board(path).type)
    assert seen == set(BOARD_TYPES), f"no example for {sorted(set(BOARD_TYPES) - seen)}"


# ------------------------------------------------------------------------------- pose formats

POSE_PAGE = blocks("pose-formats.md")
POSE_BLOCKS = [b for b in POSE_PAGE if "poses" in b.opts]


def _read(block: Block, folder: Path):
    from pipeline.poses.readers import read_poses

    inv = block.opts.get("inverted")
    return read_poses(folder / block.opts.get("read", block.filename),
                      kind=block.opts.get("kind", "robot"), units=block.opts.get("units"),
                      rotation=block.opts.get("rotation"),
                      inverted=None if inv is None else inv.lower() == "true",
                      time_column=block.opts.get("time_column"))


@pytest.mark.parametrize("block", POSE_BLOCKS, ids=lambda b: b.label)
def test_docs_pose_example_reads(block, tmp_path):
    _materialise(POSE_PAGE[: block.index + 1], tmp_path)
    series = _read(block, tmp_path)
    assert len(series) == int(block.opts["poses"]), series.form


def test_docs_pose_examples_cover_every_reader_form(tmp_path):
    """The page shows each family of forms the reader knows (module docstring of readers.py)."""
    _materialise(POSE_PAGE, tmp_path)
    formats = {_read(b, tmp_path).form["format"] for b in POSE_BLOCKS}
    exact = {"csv", "ur_rtde-csv", "tum", "rows-6", "rows-7", "rows-12", "rows-16",
             "matrix-4x4-text", "tabb-count-4x4", "ur-literal", "npz-rvec-tvec"}
    assert exact <= formats, sorted(exact - formats)
    for part in ("-matrices", "-records", "-pairs", "folder["):
        assert any(part in f for f in formats), (part, sorted(formats))
    assert any(f.startswith("json") for f in formats) and any(f.startswith("yaml") for f in formats)


def test_docs_pose_examples_say_what_they_hold(tmp_path):
    """Robot examples read as T_base_tcp, camera examples as T_cam_board (the defaults)."""
    _materialise(POSE_PAGE, tmp_path)
    for b in POSE_BLOCKS:
        s = _read(b, tmp_path)
        want = "T_cam_board" if b.opts.get("kind") == "camera" else "T_base_tcp"
        assert s.form["holds"] == want, b.label


# -------------------------------------------------------------------------------------- index

def test_docs_index_lists_every_page():
    index = (DOCS / "README.md").read_text(encoding="utf-8")
    linked = set(re.findall(r"\]\(([A-Za-z0-9_\-]+\.md)\)", index))
    pages = {p.name for p in DOCS.glob("*.md")} - {"README.md"}
    assert pages <= linked, f"pages missing from docs/README.md: {sorted(pages - linked)}"


def test_docs_have_no_placeholders():
    bad = []
    for page in sorted(DOCS.glob("*.md")):
        for no, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
            if re.search(r"\b(TODO|TBD|FIXME|XXX)\b|coming soon|to be written", line, re.I):
                bad.append(f"{page.name}:{no}: {line.strip()[:80]}")
    assert not bad, bad
