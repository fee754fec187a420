"""Valid trees load into validated models the builder and runtime can use as they are."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from executive import registry
from executive.tree.loader import LoadedTree, TreeLoadError, load_tree, resolve_params
from executive.tree.spec import (
    GuardNode,
    ParallelNode,
    RetryNode,
    SequenceNode,
    SkillNode,
    SubtreeNode,
    TimeoutNode,
    children_of,
)

Load = Callable[..., LoadedTree]

VALID = ["grasp_and_pull.yaml", "dissect_round.yaml", "all_kinds.yaml", "anchors.yaml"]


def _skill_nodes(node: Any) -> list[SkillNode]:
    found = [node] if isinstance(node, SkillNode) else []
    for _, child in children_of(node):
        found.extend(_skill_nodes(child))
    return found


@pytest.mark.parametrize("name", VALID)
def test_valid_tree_round_trips_through_a_dump(load: Load, tmp_path: Path, name: str) -> None:
    """load -> dump the model as YAML -> load again gives an equal, equally validated tree."""
    loaded = load(f"valid/{name}")
    for include, child in loaded.subtrees.items():
        (tmp_path / loaded.spec.include[include]).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / loaded.spec.include[include]).write_text(
            yaml.safe_dump(child.spec.model_dump(mode="json"), sort_keys=False)
        )
    dumped = tmp_path / name
    dumped.write_text(yaml.safe_dump(loaded.spec.model_dump(mode="json"), sort_keys=False))
    again = load(dumped)
    assert again.spec == loaded.spec
    assert again.blackboard == loaded.blackboard


def test_round_trip_compares_validated_parameters_too(load: Load) -> None:
    """Equality is not vacuous: the same structure with other parameters differs."""
    first = load("valid/anchors.yaml").spec
    nodes = _skill_nodes(first.root)
    assert nodes[0].validated != nodes[1].validated
    assert nodes[0].validated.offset == pytest.approx(0.001)
    assert nodes[1].validated.offset == pytest.approx(0.002)  # merge key overridden
    assert nodes[1].validated.arm == "psm2"  # merged in from the anchor


def test_every_parameterised_node_has_its_validated_params(load: Load) -> None:
    loaded = load("valid/grasp_and_pull.yaml")
    root = loaded.spec.root
    assert isinstance(root, SequenceNode)
    guard = root.sequence.children[0]
    assert isinstance(guard, GuardNode)
    fresh, ready = guard.guard.conditions
    assert fresh.condition == "scene_fresh"
    assert fresh.validated.max_age == pytest.approx(0.3)  # the Params default
    assert ready.validated.arm == "psm2"
    timeout = guard.guard.child
    assert isinstance(timeout, TimeoutNode)
    assert timeout.timeout.duration == pytest.approx(10.0)
    approach = timeout.timeout.child
    assert isinstance(approach, SkillNode)
    assert approach.validated.offset == pytest.approx(0.003)  # "3 mm" from the blackboard
    assert approach.validated.speed == pytest.approx(0.005)


def test_blackboard_refs_are_recorded_on_the_node(load: Load) -> None:
    loaded = load("valid/grasp_and_pull.yaml")
    approach, pull = _skill_nodes(loaded.spec.root)
    assert dict(approach.refs) == {"offset": "grasp_offset"}
    assert dict(pull.refs) == {"speed": "pull_speed"}
    assert pull.params["max_deviation"] == "1.5 mm"  # raw params stay as written
    with pytest.raises(TypeError):
        approach.refs["arm"] = "x"  # type: ignore[index]


def test_resolve_params_rereads_refs_from_the_live_blackboard(load: Load) -> None:
    approach, _ = _skill_nodes(load("valid/grasp_and_pull.yaml").spec.root)
    live = resolve_params(approach, {"grasp_offset": "5 mm"})
    assert live.offset == pytest.approx(0.005)
    assert live.arm == "psm2"
    with pytest.raises(ValidationError):
        resolve_params(approach, {"grasp_offset": "5 s"})
    with pytest.raises(KeyError):
        resolve_params(approach, {})


def test_double_dollar_is_a_literal_string_not_a_ref(load: Load) -> None:
    loaded = load("valid/all_kinds.yaml")
    labels = [n.validated.label for n in _skill_nodes(loaded.spec.root) if n.skill == "hold"]
    assert "$literal" in labels
    assert all(not n.refs for n in _skill_nodes(loaded.spec.root))


def test_blackboard_merges_included_defaults_with_their_origins(load: Load) -> None:
    loaded = load("valid/grasp_and_pull.yaml")
    assert loaded.blackboard == {"grasp_offset": "3 mm", "pull_speed": "2 mm/s", "burst": "500 ms"}
    assert loaded.blackboard_origins["grasp_offset"].endswith("grasp_and_pull.yaml:6:3")
    assert loaded.blackboard_origins["burst"].endswith("dissect_round.yaml:4:3")


def test_included_trees_are_loaded_and_found_from_their_subtree_node(load: Load) -> None:
    loaded = load("valid/grasp_and_pull.yaml")
    root = loaded.spec.root
    assert isinstance(root, SequenceNode)
    node = root.sequence.children[2]
    assert isinstance(node, SubtreeNode)
    included = loaded.subtree(node)
    assert included is loaded.subtrees["dissect_round"]
    assert included.spec.name == "dissect_round"
    energize = _skill_nodes(included.spec.root)[1]
    assert energize.validated.duration == pytest.approx(0.5)
    assert dict(energize.refs) == {"duration": "burst"}
    with pytest.raises(LookupError):
        loaded.subtree("nothing")


def test_sha256_covers_the_file_and_its_includes(
    load: Load, tmp_path: Path, data_dir: Path
) -> None:
    for name in ("grasp_and_pull.yaml", "dissect_round.yaml"):
        (tmp_path / name).write_bytes((data_dir / "valid" / name).read_bytes())
    before = load(tmp_path / "grasp_and_pull.yaml").sha256
    assert before == load(tmp_path / "grasp_and_pull.yaml").sha256
    assert len(before) == 64
    included = tmp_path / "dissect_round.yaml"
    included.write_text(included.read_text().replace("duration: 20 s", "duration: 21 s"))
    assert load(tmp_path / "grasp_and_pull.yaml").sha256 != before


def test_parallel_policy_and_decorator_fields_are_typed(load: Load) -> None:
    loaded = load("valid/all_kinds.yaml")
    nodes = {type(node).__name__: node for node in _walk(loaded.spec.root)}
    retry = nodes["RetryNode"]
    assert isinstance(retry, RetryNode)
    assert retry.retry.attempts == 3
    assert retry.retry.backoff == pytest.approx(0.5)
    assert retry.retry.recovery is not None
    parallel = nodes["ParallelNode"]
    assert isinstance(parallel, ParallelNode)
    assert (parallel.parallel.policy, parallel.parallel.n) == ("n", 2)


def test_spec_defaults_are_the_documented_ones(load: Load) -> None:
    """A sequence remembers its running child; a selector re-checks from the top."""
    loaded = load("valid/grasp_and_pull.yaml")
    assert isinstance(loaded.spec.root, SequenceNode)
    assert loaded.spec.root.sequence.memory is True
    selector = load("valid/all_kinds.yaml").spec.root
    assert selector.selector.memory is False  # type: ignore[union-attr]


def test_location_maps_a_yaml_path_to_file_line_col(load: Load) -> None:
    loaded = load("valid/grasp_and_pull.yaml")
    where = loaded.location(("root", "sequence", "children", 2))
    assert where == f"{loaded.path}:31:9"


def test_the_default_registries_are_used_when_none_are_given(tmp_path: Path) -> None:
    class Probe:
        motion = False
        irreversible = False
        requests_energy = False

        class Params(BaseModel):
            model_config = ConfigDict(extra="forbid")

    tree = tmp_path / "t.yaml"
    tree.write_text("name: t\nversion: 1\nroot: {skill: tree_tests_probe}\n")
    with pytest.raises(TreeLoadError):
        load_tree(tree)
    with registry.skills.temporarily("tree_tests_probe", Probe):
        loaded = load_tree(tree)
    assert isinstance(loaded.spec.root, SkillNode)
    assert isinstance(loaded.spec.root.validated, Probe.Params)


def test_validated_and_refs_cannot_be_written_in_yaml(diagnose: Any, tmp_path: Path) -> None:
    tree = tmp_path / "t.yaml"
    tree.write_text("name: t\nversion: 1\nroot: {skill: hold, validated: 1}\n")
    (error,) = diagnose(tree)
    assert "unknown field 'validated' in skill node" in error.message


def _walk(node: Any) -> list[Any]:
    found = [node]
    for _, child in children_of(node):
        found.extend(_walk(child))
    return found
