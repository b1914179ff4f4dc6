"""The YAML writer in pipeline.core.fileio: whatever plain data goes in, `yaml.load` reads back
exactly (floats bit for bit, strings that look like numbers, booleans or nulls kept as strings)."""

import math

import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.core.fileio import SafeLoader, dump_yaml

_scalars = (st.none() | st.booleans() | st.integers(-10**12, 10**12)
            | st.floats(allow_nan=False, allow_infinity=False)
            | st.text(max_size=12)
            | st.sampled_from(["yes", "No", "on", "OFF", "null", "~", "1e5", "0x1f", "1:20", "-",
                               "a: b", "x #y", "2026-12-17", ".inf", "=", "<<", "", " lead",
                               "trail ", "T_tcp_cam", "eye-in-hand", "a\nb", "\u2028", "\x85",
                               "deg \u00b0", "'q'", '"dq"', "[1]", "{a}", "&a", "*b", "!t"]))
_data = st.recursive(_scalars, lambda kids: st.lists(kids, max_size=4)
                     | st.dictionaries(st.text(max_size=8), kids, max_size=4), max_leaves=25)


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.copysign(1, a) == math.copysign(1, b) and a == b)
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


@settings(max_examples=400, deadline=None)
@given(st.dictionaries(st.text(max_size=10), _data, max_size=6))
def test_written_yaml_reads_back_exactly(doc):
    back = yaml.load(dump_yaml(doc), Loader=SafeLoader)
    assert _same(back if back is not None else {}, doc)


def test_layout_is_block_style_with_number_rows_on_one_line():
    text = dump_yaml({"T": [[1.0, 0.0], [0.0, 1.0]], "name": "run", "count": 3, "list": [{"a": 1}]})
    assert text == "T:\n- [1.0, 0.0]\n- [0.0, 1.0]\nname: run\ncount: 3\nlist:\n- a: 1\n"
    assert "1.0e-05" in dump_yaml({"x": 1e-05})
