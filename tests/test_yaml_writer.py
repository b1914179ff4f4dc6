"""The YAML writer in pipeline.core.fileio: whatever plain data goes in, `yaml.load` reads back
exactly (floats bit for bit, strings that look like numbers, booleans or nulls kept as strings)."""

import math

import numpy as np
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from pipeline.core.fileio import SafeLoader, dump_yaml, plain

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


def _element_wise(a):
    """`plain`'s rule spelled out element by element: builtins, non-finite floats as None."""
    if isinstance(a, list):
        return [_element_wise(x) for x in a]
    if isinstance(a, float):
        return a if math.isfinite(a) else None
    return a


_arrays = st.sampled_from(["f8", "f4", "i8", "u1", "?"]).flatmap(
    lambda dt: hnp.arrays(np.dtype(dt), hnp.array_shapes(min_dims=0, max_dims=3, max_side=4)))


@settings(max_examples=200, deadline=None)
@given(_arrays)
def test_plain_converts_arrays_whole_as_element_by_element(a):
    got = plain(a)
    assert _same(got, _element_wise(a.tolist()))
    flat = got if isinstance(got, list) else [got]
    while flat and isinstance(flat[0], list):
        flat = [x for row in flat for x in row]
    assert all(x is None or type(x) in (bool, int, float) for x in flat)
