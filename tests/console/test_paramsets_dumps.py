"""The parameter-set writer: what it writes is read back by the standard library's TOML
reader (tomllib, not the writer's own) as the tree it was given, minus what it leaves out."""

from __future__ import annotations

import math
import tomllib
from typing import Any

from hypothesis import given
from hypothesis import strategies as st

from ehss_rt.console.paramsets import dumps

KEYS = st.text(min_size=1, max_size=12)  # any key: "a.b", quotes, spaces, unicode
VALUES = (st.booleans() | st.integers(-(2**63), 2**63 - 1)
          | st.floats(allow_nan=False) | st.text(max_size=20))
TREES = st.recursive(st.dictionaries(KEYS, VALUES | st.lists(VALUES, max_size=3)),
                     lambda sub: st.dictionaries(KEYS, sub, max_size=4), max_leaves=20)


@given(TREES)
def test_a_tree_reads_back_as_it_was(tree: dict[str, Any]) -> None:
    tree = {k: v for k, v in tree.items() if not k.startswith("_")}
    assert tomllib.loads(dumps(tree)) == tree


def test_none_and_the_loaders_keys_are_left_out_and_the_comment_leads() -> None:
    text = dumps({"_source": "x.toml", "loop": {"rate_hz": 1000.0, "cpu": None},
                  "safety": {"u_max_v": math.inf, "t": {"q": math.nan}}}, "line one\nline two")
    assert text.startswith("# line one\n# line two\n")
    back = tomllib.loads(text)
    assert back["loop"] == {"rate_hz": 1000.0} and "_source" not in back
    assert back["safety"]["u_max_v"] == math.inf and math.isnan(back["safety"]["t"]["q"])
