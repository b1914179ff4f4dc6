"""The user documentation keeps its promises: every board example in docs/boards.md loads, every
pose-file example in docs/pose-formats.md reads to the number of poses it states, every config
example in docs/config.md validates and its key tables match the schema, docs/result.md names every
fixed key, threshold and reason code the code has, and the index lists every page.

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
- Every `yaml` block of config.md is a complete calibration config for
  `pipeline.run.config.config_from_mapping` (the test creates the files it names); the one flagged
  `session` is exactly what `handeye capture` writes.  config.md's key tables (`key | type |
  default | meaning`) and result.md's tables (fixed keys, transform forms, thresholds, reason
  codes, exit statuses) are compared with the code.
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
    """The page shows each family of forms the readers know (module docstring of readers.py)."""
    _materialise(POSE_PAGE, tmp_path)
    formats = {_read(b, tmp_path).form.format for b in POSE_BLOCKS}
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
        assert s.form.holds == want, b.label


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


# ------------------------------------------------------------------------------------- tables

_CELL_SPLIT = re.compile(r"(?<!\\)\|")


def _table_rows(page: str, header: list[str]) -> list[list[str]]:
    """The body rows (cells stripped) of every table on `page` whose header row is `header`."""
    rows, inside = [], False
    for line in (DOCS / page).read_text(encoding="utf-8").splitlines():
        s = line.strip()
        if not s.startswith("|"):
            inside = False
            continue
        cells = [c.strip() for c in _CELL_SPLIT.split(s.strip().strip("|"))]
        if cells == header:
            inside = True
        elif inside and not set(s) <= set("|-: "):
            rows.append(cells)
    return rows


def _code(cell: str) -> str:
    """`text` -> text (a cell holding one code span)."""
    return cell[1:-1] if len(cell) >= 2 and cell[0] == cell[-1] == "`" else cell


def _value(cell: str):
    import yaml

    return yaml.safe_load(_code(cell))


def _same(doc_value, default) -> bool:
    """A documented default equals the code's: same null/bool, numbers equal (an int may stand for
    a float default, never a bool for a number), strings equal."""
    if default is None or isinstance(default, bool) or isinstance(doc_value, bool):
        return doc_value is default
    if isinstance(default, (int, float)):
        return isinstance(doc_value, (int, float)) and float(doc_value) == float(default) and \
            (not isinstance(default, int) or isinstance(doc_value, int))
    return doc_value == default


# ------------------------------------------------------------------------------------- config

CONFIG_HEADER = ["key", "type", "default", "meaning"]


def _config_table() -> dict:
    documented = {}
    for cells in _table_rows("config.md", CONFIG_HEADER):
        key = _code(cells[0])
        assert key not in documented, f"config.md documents {key} twice"
        documented[key] = cells[2]
    return documented


def test_docs_config_documents_every_key_with_its_default():
    """Every key of the schema (nested keys dotted) has a row in config.md's key tables, and its
    default cell says what the schema does: `required`, a mapping's defaults given key by key
    below it, or the default value itself."""
    from pipeline.run.config import config_schema

    documented = _config_table()
    schema = {r["key"]: r for r in config_schema().describe()}
    assert not set(schema) - set(documented), f"keys missing: {sorted(set(schema) - set(documented))}"
    assert not set(documented) - set(schema), f"no such keys: {sorted(set(documented) - set(schema))}"
    for key, row in schema.items():
        cell = documented[key]
        if row["required"]:
            assert cell == "required", (key, cell)
        elif isinstance(row["default"], dict):
            children = {k[len(key) + 1:]: _value(documented[k]) for k in schema
                        if k.startswith(key + ".") and "." not in k[len(key) + 1:]}
            assert children == row["default"], (key, children, row["default"])
            assert f"`{key}.*`" in cell, (key, cell)
        else:
            assert _same(_value(cell), row["default"]), (key, cell, row["default"])


CONFIG_YAML = [b for b in blocks("config.md") if b.lang == "yaml"]
_FILE_KEYS = ("board", "camera", "image_times", "ground_truth")


def _inputs_for(data: dict, folder: Path) -> None:
    """Create every path a config example names (empty files, the images folder) in `folder`."""
    def make(rel: str, folder_wanted: bool):
        assert not os.path.isabs(rel) and not rel.startswith("~"), f"example path {rel!r} is absolute"
        p = folder / rel
        if folder_wanted or rel.endswith("/"):
            p.mkdir(parents=True, exist_ok=True)
        else:
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text("", encoding="utf-8")

    for key in ("robot_poses", "camera_poses"):
        v = data.get(key)
        path = v if isinstance(v, str) else (v or {}).get("path")
        if path:
            make(path, False)
    if isinstance(data.get("images"), str):
        make(data["images"], True)
    for key in _FILE_KEYS:
        if isinstance(data.get(key), str):
            make(data[key], False)


@pytest.mark.parametrize("block", CONFIG_YAML, ids=lambda b: b.label)
def test_docs_config_example_validates(block, tmp_path):
    import yaml

    from pipeline.run.config import CalibrationConfig, config_from_mapping

    data = yaml.safe_load(block.text)
    _inputs_for(data, tmp_path)
    cfg = config_from_mapping(data, tmp_path, source=tmp_path / "config.yaml")
    assert isinstance(cfg, CalibrationConfig)


def test_docs_config_examples_cover_images_pose_pairs_and_a_session():
    import yaml

    docs = [yaml.safe_load(b.text) for b in CONFIG_YAML]
    assert any(d.get("images") and not d.get("camera") for d in docs), "photos, intrinsics estimated"
    assert any(d.get("camera_poses") and not d.get("images") for d in docs), "pose pairs only"
    assert [b for b in CONFIG_YAML if "session" in b.flags], "a capture session"


def test_docs_config_session_example_is_what_capture_writes():
    import yaml

    from pipeline.capture.session import session_config

    (block,) = [b for b in CONFIG_YAML if "session" in b.flags]
    data = yaml.safe_load(block.text)
    assert data == session_config(data.get("board"), data["setup"], data.get("camera"),
                                  data.get("method"))


def test_docs_config_maps_every_option_of_calibrate_and_solve():
    import typer

    from cli.main import app

    text = (DOCS / "config.md").read_text(encoding="utf-8")
    group = typer.main.get_command(app)
    missing = []
    for name in ("calibrate", "solve"):
        for p in group.commands[name].params:
            if getattr(p, "param_type_name", None) == "option":   # typer bundles its own click
                missing += [f"{name} {o}" for o in (*p.opts, *p.secondary_opts)
                            if o.startswith("--") and f"`{o}" not in text]
    assert not missing, missing


# ------------------------------------------------------------------------------------- result

def test_docs_result_lists_every_reason_code():
    from pipeline.core.reasons import CODES

    rows = _table_rows("result.md", ["code", "stage", "the sample was dropped because"])
    listed = [_code(r[0]) for r in rows]
    assert sorted(listed) == sorted(CODES), (sorted(set(CODES) - set(listed)),
                                             sorted(set(listed) - set(CODES)))


def test_docs_result_lists_every_threshold_with_its_default():
    from dataclasses import fields

    from pipeline.assess.verdict import Thresholds

    rows = {_code(r[0]): _value(r[1]) for r in _table_rows("result.md",
                                                          ["threshold", "default", "check", "limit"])}
    base = Thresholds()
    for f in fields(Thresholds):
        assert f.name in rows, f"threshold {f.name} missing from result.md"
        assert _same(rows[f.name], getattr(base, f.name)), (f.name, rows[f.name])
    assert set(rows) == {f.name for f in fields(Thresholds)}


def test_docs_result_names_every_fixed_key_and_transform_form():
    from pipeline.assess.verdict import LEVELS
    from pipeline.output.result import FIXED_KEYS, TRANSFORM_KEYS

    text = (DOCS / "result.md").read_text(encoding="utf-8")
    fixed = {_code(r[0]) for r in _table_rows("result.md", ["key", "what it holds"])}
    forms = {_code(r[0]) for r in _table_rows("result.md", ["key", "form"])}
    assert set(FIXED_KEYS) <= fixed, sorted(set(FIXED_KEYS) - fixed)
    assert set(TRANSFORM_KEYS) == forms, sorted(set(TRANSFORM_KEYS) ^ forms)
    assert all(f"`{k}`" in text for k in (*FIXED_KEYS, *TRANSFORM_KEYS, *LEVELS))


def test_docs_result_example_is_a_consistent_result(tmp_path):
    from pipeline.output.result import FIXED_KEYS, check_consistency, read_result

    (block,) = [b for b in blocks("result.md") if b.filename == "handeye.yaml"]
    path = tmp_path / "handeye.yaml"
    path.write_text(block.text, encoding="utf-8")
    doc = read_result(path)
    check_consistency(doc)
    assert list(doc)[:len(FIXED_KEYS)] == list(FIXED_KEYS)


def test_docs_result_exit_statuses_cover_every_error_class():
    from pipeline.core import errors

    statuses = {int(r[0]) for r in _table_rows("result.md", ["status", "when"])}
    classes = {getattr(errors, n).exit_code for n in dir(errors)
               if isinstance(getattr(errors, n), type) and issubclass(getattr(errors, n),
                                                                      errors.HandEyeError)}
    assert {0, 1, 2, 3} | classes <= statuses, statuses


def test_docs_result_documents_every_block_of_a_real_result(tmp_path):
    """A real run (photos, estimated intrinsics, ground truth): every top-level key it writes is
    named on the page."""
    from cli.main import main
    from pipeline.output.result import read_result

    cfg = ROOT / "examples" / "eye_in_hand" / "config.yaml"
    assert main(["calibrate", str(cfg), "-o", str(tmp_path / "out"), "--bootstrap", "4",
                 "--no-report", "--no-progress"]) == 0
    doc = read_result(tmp_path / "out" / "handeye.yaml")
    text = (DOCS / "result.md").read_text(encoding="utf-8")
    missing = [k for k in doc if f"`{k}`" not in text]
    assert not missing, missing
