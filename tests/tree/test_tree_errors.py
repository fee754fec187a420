"""Every mistake in a tree file is an error with file:line:col, the offending key and a hint.

Each case below is one malformed file in ``data/invalid``; the comment-free YAML there is the
input, the row is the specification of what the author must be told and where.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from executive.registry import Registry
from executive.tree.diagnostics import Diagnostic
from executive.tree.loader import TreeLoadError, format_diagnostics, load_tree

Diagnose = Callable[..., list[Diagnostic]]


@dataclass(frozen=True)
class Case:
    file: str
    line: int
    column: int
    key: str
    says: tuple[str, ...]  # fragments the message must contain, in order


CASES = {
    "unknown skill, with suggestion and the known list": Case(
        "unknown_skill.yaml", 7, 14, "root.timeout.child.skill",
        ("unknown skill 'aproach'", "did you mean 'approach'?",
         "Known skills: approach, energize, follow_boundary, grasp, hold"),
    ),
    "unknown parameter, with suggestion and the skill's parameters": Case(
        "unknown_param.yaml", 10, 9, "root.timeout.child.params.sped",
        ("unknown parameter 'sped' for skill 'approach'", "did you mean 'speed'?",
         "Parameters: arm, offset, speed"),
    ),
    "wrong type of a field": Case(
        "wrong_type.yaml", 5, 15, "root.retry.attempts",
        ("'attempts' must be a valid integer", "(got 'three')"),
    ),
    "unknown unit": Case(
        "bad_unit.yaml", 8, 35, "root.timeout.child.params.offset",
        ("parameter 'offset' of skill 'approach'", "unknown unit 'mmm' for a length",
         "use one of: m, cm, mm"),
    ),
    "unit of the wrong dimension": Case(
        "wrong_dimension.yaml", 10, 17, "root.timeout.child.params.offset",
        ("'s' is a unit of duration, not length",),
    ),
    "decorator without its child, pointed at the decorator": Case(
        "missing_child.yaml", 7, 9, "root.sequence.children[1].retry", ("'retry' needs 'child'",),
    ),
    "composite with no children": Case(
        "empty_children.yaml", 6, 15, "root.selector.children",
        ("'selector' needs at least one child",),
    ),
    "misspelt parallel policy is an error, not a default": Case(
        "misspelt_policy.yaml", 5, 13, "root.parallel.policy",
        ("unknown parallel policy 'al'", "did you mean 'all'?", "Use one of: all, one, n"),
    ),
    "policy n without n": Case(
        "policy_n_without_n.yaml", 4, 3, "root.parallel", ("policy 'n' needs 'n:",),
    ),
    "n larger than the number of children": Case(
        "n_too_large.yaml", 4, 3, "root.parallel", ("n=3 but the parallel has only 2 children",),
    ),
    "include of a missing file, at the include entry": Case(
        "missing_include.yaml", 4, 12, "include.dissect",
        ("included file 'no_such_file.yaml' not found", "no_such_file.yaml)"),
    ),
    "subtree naming no include": Case(
        "unknown_subtree.yaml", 8, 18, "root.sequence.children[0].subtree",
        ("unknown subtree 'disect_round'", "did you mean 'dissect_round'?",
         "Included: dissect_round"),
    ),
    "bad indentation gives the YAML mark": Case(
        "bad_indentation.yaml", 7, 6, "",
        ("YAML syntax error", "expected <block end>", "check the indentation"),
    ),
    "tabs": Case("tabs.yaml", 4, 1, "", ("'\\t'", "tabs cannot indent YAML, use spaces")),
    "duplicate key, at the second occurrence": Case(
        "duplicate_key.yaml", 8, 5, "root.sequence.name",
        ("duplicate key 'name' (first at line 5, column 5)", "silently keep only the last"),
    ),
    "unknown node kind, with suggestion": Case(
        "unknown_kind.yaml", 4, 3, "root.sequnce",
        ("unknown node kind 'sequnce'", "did you mean 'sequence'?", "Node kinds: sequence,"),
    ),
    "two kind keys in one node": Case(
        "two_kinds.yaml", 7, 9, "root.sequence.children[0].condition",
        ("a node has exactly one kind, this one has 'skill' and 'condition'",),
    ),
    "a field written beside the kind instead of under it": Case(
        "name_beside_kind.yaml", 7, 3, "root.name",
        ("'name' belongs inside 'sequence:'", "indent it"),
    ),
    "unknown field of a leaf, with suggestion": Case(
        "unknown_node_field.yaml", 5, 3, "root.parms",
        ("unknown field 'parms' in skill node", "did you mean 'params'?",
         "Fields: skill, name, params, confirm"),
    ),
    "a child written as a bare name": Case(
        "child_is_string.yaml", 5, 12, "root.invert.child",
        ("expected a node", "not the string 'hold'", "write '{skill: hold}'"),
    ),
    "unknown top-level key, with suggestion": Case(
        "unknown_top_key.yaml", 3, 1, "blackbaord",
        ("unknown field 'blackbaord' in the tree file", "did you mean 'blackboard'?"),
    ),
    "missing root": Case("missing_root.yaml", 1, 1, "", ("the tree file needs 'root'",)),
    "missing name": Case("missing_name.yaml", 1, 1, "", ("the tree file needs 'name'",)),
    "empty name": Case("empty_name.yaml", 1, 7, "name", ("'name' must not be empty",)),
    "top level is a list": Case(
        "list_top_level.yaml", 1, 1, "", ("a tree file must be a mapping", "not a list"),
    ),
    "empty file": Case("empty.yaml", 1, 1, "", ("the file is empty",)),
    "file of only comments": Case("comment_only.yaml", 1, 1, "", ("the file is empty",)),
    "binary garbage": Case(
        "binary.yaml", 1, 1, "", ("not a UTF-8 text file", "byte 0x89", "binary file"),
    ),
    "a NUL character in UTF-8 text": Case(
        "nul_character.yaml", 3, 17, "", ("character #x0000 is not allowed",),
    ),
    "two YAML documents in one file": Case(
        "two_documents.yaml", 4, 1, "", ("one YAML document", "a second one starts here"),
    ),
    "blackboard reference to an unknown key, with suggestion": Case(
        "unknown_blackboard_key.yaml", 10, 35, "root.timeout.child.params.offset",
        ("parameter 'offset': unknown blackboard key 'grasp_ofset'",
         "did you mean 'grasp_offset'?", "Blackboard keys: grasp_offset"),
    ),
    "blackboard default of the wrong type for the parameter using it": Case(
        "blackboard_wrong_type.yaml", 10, 35, "root.timeout.child.params.offset",
        ("takes blackboard default 'grasp_offset' = '3 s'", "blackboard_wrong_type.yaml:4:3",
         "'s' is a unit of duration, not length"),
    ),
    "a '$' value that is not a reference": Case(
        "bad_reference.yaml", 5, 19, "root.params.label",
        ("'$not a key' is not a blackboard reference", "write '$$not a key'"),
    ),
    "blackboard key that cannot be referred to": Case(
        "bad_blackboard_key.yaml", 4, 3, "blackboard.grasp offset",
        ("blackboard key 'grasp offset' must be one word",),
    ),
    "blackboard default conflicting with an include's": Case(
        "conflict_main.yaml", 4, 3, "blackboard.burst",
        ("blackboard default 'burst' = '200 ms' conflicts with '500 ms'",
         "dissect_round.yaml:4:3", "from include 'dissect_round'"),
    ),
    "negative timeout": Case(
        "negative_timeout.yaml", 5, 15, "root.timeout.duration",
        ("'duration' must be greater than 0", "(got '-2 s')"),
    ),
    "huge retry attempts": Case(
        "huge_retry.yaml", 5, 15, "root.retry.attempts",
        ("'attempts' must be less than or equal to 100", "(got 1000000000000)"),
    ),
    "repeat with both count and until": Case(
        "repeat_count_and_until.yaml", 4, 3, "root.repeat",
        ("repeat needs exactly one of 'count' or 'until'",),
    ),
    "guard with no conditions": Case(
        "guard_no_conditions.yaml", 5, 17, "root.guard.conditions",
        ("'guard' needs at least one condition",),
    ),
    "unknown condition in a guard, by shorthand name": Case(
        "unknown_condition.yaml", 7, 9, "root.guard.conditions[1]",
        ("unknown condition 'arm_redy'", "did you mean 'arm_ready'?",
         "Known conditions: arm_ready, boundary_linear, scene_fresh"),
    ),
    "condition parameter error inside a guard": Case(
        "condition_param_error.yaml", 7, 23, "root.guard.conditions[0].params.arm",
        ("unknown value 'psm3' for parameter 'arm' of condition 'arm_ready'",
         "Use one of: psm1, psm2"),
    ),
    "missing required parameter, at the params mapping": Case(
        "missing_param.yaml", 8, 7, "root.timeout.child.params",
        ("skill 'approach' needs parameter 'arm'",),
    ),
}


@pytest.mark.parametrize("case", list(CASES.values()), ids=list(CASES))
def test_malformed_tree_reports_one_positioned_error(
    diagnose: Diagnose, data_dir: Path, case: Case
) -> None:
    (error,) = diagnose(f"invalid/{case.file}")
    assert Path(error.file) == data_dir / "invalid" / case.file
    assert (error.line, error.column, error.key) == (case.line, case.column, case.key)
    assert error.severity == "error"
    position = 0
    for fragment in case.says:
        found = error.message.find(fragment, position)
        assert found >= 0, f"{fragment!r} not in {error.message!r} (after position {position})"
        position = found + len(fragment)


def test_there_are_at_least_thirty_malformed_cases() -> None:
    assert len(CASES) >= 30


def test_include_cycle_is_rejected_with_the_chain(diagnose: Diagnose) -> None:
    """a -> b -> a: the error sits at b's include of a, and names the whole chain."""
    (error,) = diagnose("invalid/cycle_a.yaml")
    assert Path(error.file).name == "cycle_b.yaml"
    assert (error.line, error.column, error.key) == (4, 6, "include.a")
    chain = error.message.removeprefix("include cycle: ").split(" -> ")
    assert [Path(step).name for step in chain] == ["cycle_a.yaml", "cycle_b.yaml", "cycle_a.yaml"]


def test_error_in_an_included_file_is_reported_in_that_file(diagnose: Diagnose) -> None:
    (error,) = diagnose("invalid/includes_broken.yaml")
    assert Path(error.file).name == "unknown_skill.yaml"
    assert (error.line, error.column) == (7, 14)
    assert "unknown skill 'aproach'" in error.message


def test_many_errors_of_one_file_are_reported_in_one_pass(diagnose: Diagnose) -> None:
    """Structure, names, parameters and refs are checked independently, so none hides another."""
    errors = diagnose("invalid/many_errors.yaml")
    found = [(e.line, e.column, e.message.split(";")[0].split(":")[0]) for e in errors]
    assert found == [
        (8, 16, "unknown skill 'aproach'"),
        (14, 41, "parameter 'offset'"),
        (14, 56, "parameter 'speed' of skill 'approach'"),
        (16, 19, "unknown parallel policy 'everyone'. Use one of"),
        (19, 21, "'attempts' must be greater than or equal to 1 (got 0)"),
        (22, 24, "unknown condition 'scene_frsh'"),
    ]
    assert "unknown blackboard key 'ofset'; did you mean 'offset'?" in errors[1].message


def test_unreadable_top_level_file_is_a_load_error_not_a_traceback(tmp_path: Path) -> None:
    with pytest.raises(TreeLoadError) as caught:
        load_tree(tmp_path / "absent.yaml")
    (error,) = caught.value.diagnostics
    assert (error.line, error.column) == (1, 1)
    assert "cannot read tree file" in error.message


def test_diagnostic_prints_like_a_compiler_message(diagnose: Diagnose) -> None:
    (error,) = diagnose("invalid/misspelt_policy.yaml")
    assert str(error) == (
        f"{error.file}:5:13: error: unknown parallel policy 'al'; did you mean 'all'? "
        "Use one of: all, one, n [root.parallel.policy]"
    )


def test_format_diagnostics_shows_the_source_line_with_a_caret_and_a_count(
    diagnose: Diagnose,
) -> None:
    text = format_diagnostics(diagnose("invalid/misspelt_policy.yaml"))
    lines = text.splitlines()
    assert lines[1] == "        policy: al"
    assert lines[2] == "    " + " " * 12 + "^"
    assert lines[2].index("^") == lines[1].index("al")
    assert lines[-1] == "1 error"
    assert format_diagnostics([]) == ""


def test_tree_load_error_message_lists_every_diagnostic(data_dir: Path) -> None:
    with pytest.raises(TreeLoadError) as caught:
        load_tree(data_dir / "invalid" / "many_errors.yaml", skills=_empty("skill"))
    message = str(caught.value)
    assert message.count("many_errors.yaml:") == len(caught.value.diagnostics)
    assert message.endswith("errors")


def test_unknown_skill_with_nothing_registered_says_so(tmp_path: Path) -> None:
    tree = tmp_path / "t.yaml"
    tree.write_text("name: t\nversion: 1\nroot:\n  skill: hold\n")
    with pytest.raises(TreeLoadError) as caught:
        load_tree(tree, skills=_empty("skill"), conditions=_empty("condition"))
    (error,) = caught.value.diagnostics
    assert error.message == "unknown skill 'hold'. Known skills: (none registered)"
    assert (error.line, error.column) == (4, 10)


def test_a_skill_module_failing_at_import_is_a_diagnostic(tmp_path: Path) -> None:
    skills = _empty("skill")
    skills.register("broken", "executive_tree_tests_no_such_module:Skill")
    tree = tmp_path / "t.yaml"
    tree.write_text("name: t\nversion: 1\nroot: {skill: broken}\n")
    with pytest.raises(TreeLoadError) as caught:
        load_tree(tree, skills=skills, conditions=_empty("condition"))
    (error,) = caught.value.diagnostics
    assert "skill 'broken' could not be loaded" in error.message
    assert (error.line, error.column) == (3, 15)


def test_non_string_key_is_an_error_with_a_hint(diagnose: Diagnose, tmp_path: Path) -> None:
    tree = tmp_path / "t.yaml"
    tree.write_text("name: t\nversion: 1\nroot:\n  skill: hold\n  params: {1: x}\n")
    (error,) = diagnose(tree)
    assert (error.line, error.column) == (5, 12)
    assert "key '1' is read by YAML as int, not a name; quote it" in error.message


def _empty(kind: str) -> Registry[Any]:
    return Registry(kind, "surgex.tests.none")


_MUTATION_CHARS = [*":-{}[]$&*#\t\n \"'x0", "\x00", "\xff"]


@settings(
    max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    st.lists(
        st.tuples(st.integers(0, 10_000), st.integers(0, 3), st.sampled_from(_MUTATION_CHARS)),
        min_size=1,
        max_size=3,
    )
)
def test_a_mangled_tree_never_escapes_as_anything_but_positioned_diagnostics(
    skills: Registry[Any],
    conditions: Registry[Any],
    data_dir: Path,
    edits: list[tuple[int, int, str]],
) -> None:
    """Whatever a keyboard slip does to a valid file, the author gets diagnostics that point
    inside the file, never a traceback."""
    text = (data_dir / "valid" / "all_kinds.yaml").read_text()
    for at, delete, insert in edits:
        at %= len(text) + 1
        text = text[:at] + insert + text[at + delete:]
    with tempfile.TemporaryDirectory() as folder:
        tree = Path(folder) / "mangled.yaml"
        tree.write_bytes(text.encode("utf-8", "surrogateescape").replace(b"\xc3\xbf", b"\xff"))
        diagnostics: list[Diagnostic] = []
        try:
            load_tree(tree, skills=skills, conditions=conditions)
        except TreeLoadError as exc:  # loading may also succeed: a slip can stay valid YAML
            diagnostics = exc.diagnostics
            assert diagnostics
        lines = max(text.count("\n") + 1, 1)
        for item in diagnostics:
            assert 1 <= item.line <= lines
            assert item.column >= 1
            assert str(item).startswith(f"{tree}:{item.line}:{item.column}: ")


def test_subtree_in_a_file_without_includes_says_how_to_include(
    diagnose: Diagnose, tmp_path: Path
) -> None:
    tree = tmp_path / "t.yaml"
    tree.write_text("name: t\nversion: 1\nroot:\n  subtree: round\n")
    (error,) = diagnose(tree)
    assert (error.line, error.column, error.key) == (4, 12, "root.subtree")
    assert error.message == (
        "unknown subtree 'round'; this file includes nothing; add 'include: {round: <file>.yaml}'"
    )


def test_two_includes_with_conflicting_defaults_error_at_the_second_include(
    diagnose: Diagnose, tmp_path: Path
) -> None:
    for name, value in (("a", "1 mm"), ("b", "2 mm"), ("c", "1 mm")):
        (tmp_path / f"{name}.yaml").write_text(
            f"name: {name}\nversion: 1\nblackboard: {{gap: {value}}}\nroot: {{skill: hold}}\n"
        )
    main = tmp_path / "main.yaml"
    main.write_text(
        "name: main\nversion: 1\ninclude:\n  a: a.yaml\n  c: c.yaml\n  b: b.yaml\n"
        "root: {subtree: a}\n"
    )
    (error,) = diagnose(main)  # a and c agree; b does not
    assert (error.line, error.column, error.key) == (6, 6, "include.b")
    assert "include 'b' sets blackboard default 'gap' = '2 mm'" in error.message
    assert "a.yaml:3:14 sets '1 mm'" in error.message
