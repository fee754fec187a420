"""YAML with positions: the same values as ``yaml.safe_load``, plus 1-based marks per path."""

from __future__ import annotations

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from executive.tree.yamlpos import (
    Mark,
    YamlSyntaxError,
    decode_source,
    format_key,
    parse_yaml,
)

DOCUMENT = """\
name: t
root:
  sequence:
    children:
      - skill: a
      - {skill: b, params: {x: 1}}
"""


def test_values_and_keys_are_positioned_1_based() -> None:
    parsed = parse_yaml(DOCUMENT)
    assert parsed.data == yaml.safe_load(DOCUMENT)
    positions = parsed.positions
    assert positions.key(("root",)) == Mark(2, 1)
    assert positions.value(("root", "sequence", "children", 0)) == Mark(5, 9)
    assert positions.value(("root", "sequence", "children", 1, "params", "x")) == Mark(6, 32)
    assert positions.key(("root", "sequence", "children", 1, "params", "x")) == Mark(6, 29)


def test_unknown_paths_fall_back_to_their_nearest_ancestor() -> None:
    positions = parse_yaml(DOCUMENT).positions
    assert positions.value(("root", "sequence", "missing", 3)) == positions.value(
        ("root", "sequence")
    )
    assert positions.key(("root", "sequence", "children", 0)) == Mark(5, 9)  # list item


def test_duplicate_keys_are_problems_and_the_last_value_is_kept() -> None:
    parsed = parse_yaml("a: 1\nb: 2\na: 3\n")
    assert parsed.data == {"a": 3, "b": 2}
    (problem,) = parsed.problems
    assert problem.mark == Mark(3, 1)
    assert problem.path == ("a",)
    assert "duplicate key 'a' (first at line 1, column 1)" in problem.message


def test_merge_keys_are_not_duplicates_and_local_keys_win() -> None:
    parsed = parse_yaml("base: &b {x: 1, y: 2}\nuse:\n  <<: *b\n  y: 3\n")
    assert parsed.data["use"] == {"x": 1, "y": 3}
    assert parsed.problems == []
    assert parsed.positions.value(("use",)) == Mark(3, 3)
    assert parsed.positions.value(("use", "y")) == Mark(4, 6)


def test_recursive_alias_is_a_syntax_error_not_a_recursion_error() -> None:
    with pytest.raises(YamlSyntaxError, match="recursive YAML alias"):
        parse_yaml("a: &x [1, *x]\n")


def test_alias_bomb_is_refused() -> None:
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, 7)]
    with pytest.raises(YamlSyntaxError, match="document too large"):
        parse_yaml("\n".join(lines) + "\n")


def test_invalid_utf8_reports_the_position_of_the_bad_byte() -> None:
    with pytest.raises(YamlSyntaxError) as caught:
        decode_source(b"name: ok\nroot: caf\xe9\n")
    assert caught.value.mark == Mark(2, 10)
    assert "byte 0xe9" in caught.value.message


def test_a_byte_order_mark_is_accepted() -> None:
    assert parse_yaml(decode_source(b"\xef\xbb\xbfa: 1\n")).data == {"a": 1}


def test_format_key_spells_indices_in_brackets() -> None:
    assert format_key(("root", "sequence", "children", 2, "params", "speed")) == (
        "root.sequence.children[2].params.speed"
    )
    assert format_key(()) == ""


_scalars = st.one_of(
    st.integers(-10**6, 10**6), st.booleans(), st.none(), st.text("abc xyz_-", max_size=8)
)
_documents = st.recursive(
    _scalars,
    lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(st.text("abcdefgh_", min_size=1, max_size=6), inner, max_size=4),
    max_leaves=20,
)


@settings(max_examples=60, deadline=None)
@given(_documents, st.sampled_from([False, True]))
def test_values_equal_safe_load_for_any_document(document: object, flow: bool) -> None:
    """Positions come for free: the data is exactly what ``yaml.safe_load`` would give."""
    text = yaml.safe_dump(document, default_flow_style=flow)
    parsed = parse_yaml(text)
    assert parsed.data == yaml.safe_load(text)
    assert parsed.problems == []
    lines = text.splitlines()
    for mark in parsed.positions.values.values():
        assert 1 <= mark.line <= max(len(lines), 1)
