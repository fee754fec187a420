"""ASCII and Graphviz pictures of a loaded tree, with readable units and expanded subtrees."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from executive.tree.loader import LoadedTree
from executive.tree.render import render_ascii, render_dot

Load = Callable[..., LoadedTree]


def test_ascii_shows_kinds_names_and_params_in_readable_units(load: Load) -> None:
    text = render_ascii(load("valid/grasp_and_pull.yaml"))
    lines = text.splitlines()
    assert lines[0].startswith("grasp_and_pull v1 (")
    assert lines[1:5] == [
        "└── sequence main memory",
        "    ├── guard [scene_fresh, arm_ready(arm=psm2)]",
        "    │   └── timeout 10 s",
        "    │       └── skill approach 'approach_grasp_point' arm=psm2 "
        "offset=$grasp_offset(3 mm)",
    ]
    assert "skill pull_until_linear arm=psm2 speed=$pull_speed(2 mm/s) max_deviation=1.5 mm" in (
        text
    )


def test_ascii_expands_subtrees_and_marks_their_file(load: Load) -> None:
    lines = render_ascii(load("valid/grasp_and_pull.yaml")).splitlines()
    subtree = next(i for i, line in enumerate(lines) if "subtree dissect_round" in line)
    assert lines[subtree].endswith("dissect_round.yaml]")
    assert lines[subtree + 1].strip().startswith(
        "└── guard energy_interlock ENERGY [scene_fresh(max_age=0.3 s)]"
    )
    assert lines[-1].strip() == "└── skill energize duration=$burst(0.5 s)"


def test_ascii_marks_the_recovery_branch_and_angles_in_degrees(load: Load) -> None:
    text = render_ascii(load("valid/all_kinds.yaml"))
    assert "retry attempts=3 backoff=0.5 s" in text
    assert "└── recovery: timeout 5 s" in text
    assert "skill grasp arm=psm2 jaw_angle=-10 deg confirm: 'close the jaws" in text
    assert "repeat until boundary_linear(max_deviation=2 mm) max=5" in text
    assert "parallel policy=n n=2" in text


def test_dot_has_one_node_per_tree_node_and_one_edge_per_parent_link(load: Load) -> None:
    loaded = load("valid/grasp_and_pull.yaml")
    dot = render_dot(loaded)
    assert dot.startswith('digraph "grasp_and_pull" {')
    assert dot.rstrip().endswith("}")
    node_lines = [line for line in dot.splitlines() if "[label=" in line]
    edge_lines = [line for line in dot.splitlines() if "->" in line]
    ascii_nodes = len(render_ascii(loaded).splitlines()) - 1
    assert len(node_lines) == ascii_nodes
    assert len(edge_lines) == ascii_nodes - 1
    assert 'label="skill\\napproach\\n' in dot


def test_dot_dashes_the_recovery_edge(load: Load) -> None:
    dot = render_dot(load("valid/all_kinds.yaml"))
    assert dot.count('[style=dashed, label="recovery"]') == 1


def test_dot_escapes_quotes_and_backslashes_in_names(load: Load, tmp_path: Path) -> None:
    tree = tmp_path / "quoted.yaml"
    tree.write_text(
        "name: 'say \"hi\"'\nversion: 1\nroot: {skill: hold, name: 'a\\b \"c\"'}\n"
    )
    dot = render_dot(load(tree))
    assert dot.startswith('digraph "say \\"hi\\"" {')
    assert 'label="skill\\nhold\\n\'a\\\\b \\"c\\"\'"' in dot
