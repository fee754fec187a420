"""The safety lint: energy only under the energy guard, motion under a timeout, and no retry
around an irreversible action without a recovery branch; seen through subtree includes."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from executive.tree.diagnostics import Diagnostic
from executive.tree.lint import (
    ENERGY_OUTSIDE_GUARD,
    MOTION_WITHOUT_TIMEOUT,
    RETRY_IRREVERSIBLE,
)
from executive.tree.loader import LoadedTree

Load = Callable[..., LoadedTree]


def _where(items: list[Diagnostic]) -> list[tuple[str, str, int, int, str]]:
    return [(Path(d.file).name, d.code, d.line, d.column, d.key) for d in items]


def test_each_rule_warns_at_the_offending_node(load: Load) -> None:
    warnings = load("lint/unsafe.yaml").warnings
    assert _where(warnings) == [
        ("unsafe.yaml", ENERGY_OUTSIDE_GUARD, 6, 9, "root.sequence.children[0]"),
        ("unsafe.yaml", MOTION_WITHOUT_TIMEOUT, 7, 9, "root.sequence.children[1]"),
        ("unsafe.yaml", RETRY_IRREVERSIBLE, 9, 9, "root.sequence.children[2]"),
    ]
    assert all(w.severity == "warning" for w in warnings)
    energy, motion, retry = (w.message for w in warnings)
    assert "skill 'energize' requests energy but has no 'guard' with 'energy: true'" in energy
    assert "skill 'approach' moves an arm but has no 'timeout' above it" in motion
    assert "retry without 'recovery' around irreversible skill 'grasp'" in retry
    assert "unsafe.yaml:15:17" in retry  # where the irreversible skill is


def test_guarded_timed_and_recoverable_tree_is_clean(load: Load) -> None:
    """A plain guard does not count as an energy guard, and a skill without motion needs no
    timeout; everything else in safe.yaml is inside the node the rules ask for."""
    assert load("lint/safe.yaml").warnings == []


def test_strict_mode_turns_warnings_into_errors(diagnose: Callable[..., list[Diagnostic]]) -> None:
    errors = diagnose("lint/unsafe.yaml", strict=True)
    assert [d.code for d in errors] == [
        ENERGY_OUTSIDE_GUARD,
        MOTION_WITHOUT_TIMEOUT,
        RETRY_IRREVERSIBLE,
    ]
    assert all(d.severity == "error" for d in errors)
    assert str(errors[0]).split(": ")[1] == "error"


def test_strict_mode_loads_a_clean_tree(load: Load) -> None:
    assert load("lint/safe.yaml", strict=True).warnings == []


def test_ancestors_in_the_including_tree_count(load: Load) -> None:
    """The same subtree is clean under an energy guard and flagged under a plain one; the
    warning sits in the included file and says which subtree reference reached it."""
    (warning,) = load("lint/through_subtrees.yaml").warnings
    assert _where([warning]) == [("energy_round.yaml", ENERGY_OUTSIDE_GUARD, 4, 3, "root")]
    assert "reached through subtree 'round' at " in warning.message
    assert warning.message.endswith("through_subtrees.yaml:17:13)")


def test_subtree_file_alone_is_linted_without_its_parents_guard(load: Load) -> None:
    (warning,) = load("lint/energy_round.yaml").warnings
    assert warning.code == ENERGY_OUTSIDE_GUARD


def test_retry_around_a_subtree_with_an_irreversible_skill_warns_at_the_retry(
    load: Load,
) -> None:
    (warning,) = load("lint/retry_over_subtree.yaml").warnings
    assert _where([warning]) == [
        ("retry_over_subtree.yaml", RETRY_IRREVERSIBLE, 10, 7, "root.guard.child")
    ]
    assert "energy_round.yaml:4:3" in warning.message


@pytest.mark.parametrize("name", ["valid/grasp_and_pull.yaml", "valid/all_kinds.yaml"])
def test_the_example_trees_pass_the_lint(load: Load, name: str) -> None:
    assert load(name, strict=True).warnings == []
