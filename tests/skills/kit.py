"""Helpers for the skills' tests: one-skill trees, live scripted Scenes, event queries."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from executive.testing import Rig, make_scene
from executive.testing.harness import RIG_REGISTRATIONS
from perception.scene import Scene

#: How old a Scene the rig serves is: captured 20 ms before it is read.
LATENCY = 0.02


def one_skill_tree(skill: str, params: Mapping[str, Any], *, timeout: str = "30 s",
                   energy: bool = False, name: str = "under_test") -> str:
    """A tree of one skill under a timeout (and an energy guard when asked)."""
    leaf = {"skill": skill, "name": name, "params": dict(params)}
    node: dict[str, Any] = {"timeout": {"duration": timeout, "child": leaf}}
    if energy:
        node = {"guard": {"energy": True,
                          "conditions": [{"condition": "arm_ready", "params": {"arm": "psm1"}}],
                          "child": node}}
    return json.dumps({"name": "t", "version": 1, "root": node})


def preempted_tree(skill: str, params: Mapping[str, Any], *, after: str = "0.3 s") -> str:
    """The skill beside a ``wait`` in a parallel(one): the wait's success preempts it."""
    leaf = {"skill": skill, "name": "under_test", "params": dict(params)}
    root = {"parallel": {"name": "race", "policy": "one", "children": [
        {"timeout": {"duration": "30 s", "child": leaf}},
        {"skill": "wait", "name": "preemptor", "params": {"duration": after}},
    ]}}
    return json.dumps({"name": "t", "version": 1, "root": root})


def camera_tip(rig: Rig, arm: str) -> np.ndarray:
    """Where the tool truly is (no kinematic bias), camera frame — what vision sees."""
    return RIG_REGISTRATIONS[arm].inverse().apply(rig.arms[arm].true_cp().position)


class LiveScenes:
    """A function of time serving Scenes that track the rig's arms (tips) and can change.

    ``build(t, rig)`` makes the Scene's base (default: the rig's curved boundary); the tips of
    both tools are added unless ``tips=False``. Set ``.rig`` after building the rig.
    """

    def __init__(self, build: Callable[[float, Rig | None], Scene] | None = None, *,
                 tips: bool = True) -> None:
        self.rig: Rig | None = None
        self.build = build or (lambda t, rig: make_scene(t, shape="curved", latency=LATENCY))
        self.tips = tips

    def __call__(self, now: float) -> Scene:
        t = max(0.0, now - LATENCY)
        scene = self.build(t, self.rig)
        if self.tips and self.rig is not None:
            base = make_scene(t, latency=LATENCY, tips={"pch": camera_tip(self.rig, "psm1"),
                                                        "fbf": camera_tip(self.rig, "psm2")})
            scene = dataclasses.replace(scene, instruments=base.instruments)
        return scene


def rig_with(tree: str, scenes: LiveScenes | None = None, **options: Any) -> Rig:
    live = scenes or LiveScenes()
    rig = Rig.from_yaml(tree, scenes=live, **options)
    live.rig = rig
    return rig


def run(rig: Rig, max_ticks: int = 1500) -> Rig:
    rig.start()
    rig.tick_until(lambda r: r.state.terminal, max_ticks=max_ticks)
    return rig


def end_of(rig: Rig, node_suffix: str = "under_test") -> dict[str, Any]:
    ends = [e for e in rig.named("node.end") if str(e["node"]).endswith(node_suffix)]
    assert ends, f"no node.end for {node_suffix}"
    return ends[-1]


def safe_stops(rig: Rig, node_suffix: str = "under_test") -> list[dict[str, Any]]:
    return [e for e in rig.named("node.safe_stop") if str(e["node"]).endswith(node_suffix)]


def last_command_is_hold(rig: Rig, arm: str) -> bool:
    return rig.arms[arm].commands[-1].kind == "hold"


def stale(age: float = 1.0) -> Callable[[float, Rig | None], Scene]:
    """Scenes captured ``age`` seconds ago (perception stopped updating)."""
    return lambda t, rig: make_scene(t - age, shape="curved", latency=0.0)
