"""The whole-column reader against the row-by-row reader: on valid files and on seeded mutations
of them (a field dropped or added, a word, NaN, a blank or comment line, quotes, CR line ends,
another delimiter), both give the same RawPoses or the same InputError (message, line, field)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.errors import InputError
from pipeline.poses.raw import numeric_rows
from pipeline.poses.readers import read_poses
from pipeline.poses.text import parse_text

HEADERS = {
    "rtde": "timestamp,host_time,actual_TCP_pose_0,actual_TCP_pose_1,actual_TCP_pose_2,"
            "actual_TCP_pose_3,actual_TCP_pose_4,actual_TCP_pose_5",
    "quat": "t,x,y,z,qx,qy,qz,qw",
    "rpy": "time;x;y;z;roll;pitch;yaw",
    "tabs": "stamp\tx\ty\tz\trx\try\trz",
    "spaces": "t x y z rx ry rz",
    "m16": ",".join(f"m{i}{j}" for i in range(4) for j in range(4)),
    "rows6": None, "tum": None, "m4": None,
}


def _rows(kind: str, rng, n: int) -> list[str]:
    t = 10.0 + np.arange(n) * 0.002
    if kind == "rtde":
        return [f"{a:.6f},{a + 7:.6f}," + ",".join(f"{v:.9f}" for v in rng.normal(0, 0.5, 6))
                for a in t]
    if kind == "quat":
        q = rng.normal(size=(n, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        return [f"{a:.4f},{x:.5f},{y:.5f},{z:.5f}," + ",".join(f"{v:.12f}" for v in qq)
                for a, (x, y, z), qq in zip(t, rng.normal(size=(n, 3)), q)]
    if kind in ("rpy", "tabs", "spaces"):
        sep = {"rpy": ";", "tabs": "\t", "spaces": " "}[kind]
        return [sep.join([f"{a:.4f}"] + [f"{v:.5f}" for v in rng.normal(0, 0.4, 6)]) for a in t]
    if kind == "rows6":
        return [" ".join(f"{v:.6f}" for v in rng.normal(0, 0.4, 6)) for _ in t]
    if kind == "tum":
        return [f"{a:.4f} 0.1 0.2 0.3 0 0 0 1" for a in t]
    if kind == "m16":
        return ["1,0,0,0.1,0,1,0,0.2,0,0,1,0.3,0,0,0,1"] * n
    return ["1 0 0 0.1", "0 1 0 0.2", "0 0 1 0.3", "0 0 0 1"] * (n // 4)     # m4


def _mutate(lines: list[str], rng) -> tuple[list[str], str]:
    lines = list(lines)
    k = int(rng.integers(1, len(lines)))
    how = rng.choice(["drop field", "add field", "word", "nan", "blank", "comment", "quote",
                      "empty field", "cr", "semicolon", "trailing blank", "none", "inf",
                      "underscore", "leading space"])
    sep = "," if "," in lines[k] else ";" if ";" in lines[k] else "\t" if "\t" in lines[k] else " "
    cells = lines[k].split(sep)
    j = int(rng.integers(0, len(cells)))
    if how == "drop field" and len(cells) > 1:
        del cells[j]
    elif how == "add field":
        cells.insert(j, "0.5")
    elif how == "word":
        cells[j] = "abc"
    elif how == "nan":
        cells[j] = "nan"
    elif how == "inf":
        cells[j] = "-inf"
    elif how == "empty field":
        cells[j] = ""
    elif how == "quote":
        cells[j] = f'"{cells[j]}"'
    elif how == "underscore":
        cells[j] = cells[j].replace(".", "_", 1) if "." in cells[j] else "1_0"
    elif how == "leading space":
        cells[j] = " " + cells[j]
    if how in ("blank", "comment"):
        lines.insert(k, "" if how == "blank" else "# a note")
    elif how == "cr":
        lines = [ln + "\r" for ln in lines]
    elif how == "semicolon":
        lines[k] = ";".join(cells)
    elif how == "trailing blank":
        lines += ["", "  "]
    else:
        lines[k] = sep.join(cells)
    return lines, str(how)


def _outcome(path, text, whole: bool):
    try:
        raw = parse_text(path, text, whole_columns=whole)
    except InputError as exc:
        return ("error", str(exc), exc.line, exc.field)
    return ("raw", raw.fmt, raw.rot_kind, raw.rot_default, raw.rot_stated, raw.t_field, raw.units,
            list(raw.lines), raw.notes, raw.pos.tobytes(), np.asarray(raw.rot).tobytes(),
            None if raw.t is None else raw.t.tobytes(), raw.names, raw.extra)


@pytest.mark.parametrize("kind", sorted(HEADERS))
def test_whole_columns_decide_as_row_by_row(kind, tmp_path):
    rng = np.random.default_rng(sum(map(ord, kind)))
    path = tmp_path / f"{kind}.txt"
    base = _rows(kind, rng, 24)
    head = [HEADERS[kind]] if HEADERS[kind] else []
    if kind == "tum":
        head = ["# timestamp tx ty tz qx qy qz qw"]
    seen = set()
    for trial in range(60):
        lines, how = (base, "none") if trial == 0 else _mutate(base, rng)
        seen.add(how)
        text = "\n".join(head + lines) + "\n"
        whole, by_row = _outcome(path, text, True), _outcome(path, text, False)
        assert whole == by_row, (kind, how)
        if text.isascii():      # read_pose_source hands an ASCII file over as its bytes
            assert _outcome(path, text.encode("ascii"), True) == whole, (kind, how)
    assert len(seen) > 8


def test_a_log_is_read_whole(tmp_path, monkeypatch):
    """A clean log takes the whole-column path (the row reader is never asked), and read_poses
    gives the row reader's series."""
    from pipeline.poses import columns

    rng = np.random.default_rng(0)
    path = tmp_path / "log.csv"
    path.write_text(HEADERS["rtde"] + "\n" + "\n".join(_rows("rtde", rng, 500)) + "\n")
    series = read_poses(path, kind="robot")

    def refuse(*_a, **_k):
        raise AssertionError("the row-by-row reader was used")

    monkeypatch.setattr(columns, "records_to_raw", refuse)
    again = read_poses(path, kind="robot")
    assert np.array_equal(again.T_base_tcp, series.T_base_tcp)
    assert again.form == series.form and len(again) == 500


def test_numeric_rows_refuses_what_it_cannot_read_whole():
    assert numeric_rows("1,2\n3,4\n", 0, ",").tolist() == [[1, 2], [3, 4]]
    for text in ("1,2\n\n3,4", "1,2\n3", "1,2\n3,x", "1,2\n3,nan", "1,2\r3,4", "1,2\x0c3,4",
                 "1,2\n3,\u00e94", "", "  \n"):
        assert numeric_rows(text, 0, ",") is None, repr(text)
    assert numeric_rows("1,2\n3,4", 0, ",", width=3) is None


def test_numeric_rows_reads_ascii_bytes_as_the_text(recwarn):
    """The bytes of an ASCII file give the text's table or its refusal, without a warning (a
    blank line, which loadtxt warns of under max_rows, is a refusal)."""
    for text in ("1,2\n3,4\n", "1,2\r\n3,4\r\n  \n", "1,2\n\n3,4", "1,2\n3,x", "1,2\r3,4",
                 "1,2\x0c3,4", "  \n", "1,2\n3,4\x1f"):
        a, b = numeric_rows(text, 0, ","), numeric_rows(text.encode("ascii"), 0, ",")
        assert (a is None and b is None) or np.array_equal(a, b), repr(text)
    assert not recwarn.list


def test_pose_source_is_the_bytes_of_an_ascii_file(tmp_path):
    from pipeline.poses.text import read_pose_source, read_text

    ascii_file, utf8_file = tmp_path / "a.csv", tmp_path / "b.csv"
    ascii_file.write_bytes(b"x,y,z,rx,ry,rz\n1,2,3,0,0,0\n")
    utf8_file.write_bytes("\ufeffx,y,z,rx,ry,rz # \u00e9\n1,2,3,0,0,0\n".encode("utf-8"))
    assert read_pose_source(ascii_file) == ascii_file.read_bytes()
    assert read_text(ascii_file) == ascii_file.read_text()
    assert read_pose_source(utf8_file) == read_text(utf8_file) == \
        "x,y,z,rx,ry,rz # \u00e9\n1,2,3,0,0,0\n"


def test_finiteness_from_the_sum_settles_overflow_without_warnings(recwarn):
    from pipeline.poses.raw import all_finite

    assert all_finite(np.array([1e308, 1e308])) and all_finite(np.zeros((0, 3)))
    assert not all_finite(np.array([np.inf, -np.inf])) and not all_finite(np.array([1.0, np.nan]))
    assert not recwarn.list
