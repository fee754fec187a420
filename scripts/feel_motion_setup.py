"""Where the sac goes under one tug of the feel on the twin probe's set-up, by the twin's truth
(docs/skills.md, "Where the sac goes under the tug"; `scripts/feel_motion.py` does the same in
the main tree's runs).

The set-up is `tests/skills/test_feel_traction_twin.py`'s: grasp mid-sac, pull 10 mm across,
cut every attachment but KEEP (`neck`: the firm neck alone; `link5`: the interface's middle
link; `freed`: none), then `feel_traction` lifted 6 mm and tugged along one tool direction,
oracle perception. Prints how far the flex vertices moved along the tug from its first station
to its farthest, as fractions of the forceps' travel (the least-moved 5 % and the median), the
seen gallbladder's trailing and leading edges the same way (the 3rd and 97th percentiles of
its mask's 3D points along the tug, as `scripts/feel_motion.py` measures them in the task),
and the load's verdict.

    .venv/bin/python scripts/feel_motion_setup.py --case neck --seed 6 --along +y
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from py_trees.common import Status

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from skills.feel_traction import edges_came_along, seen_gallbladder
from tests.safety.test_guards_twin import run_twin
from tests.skills.test_feel_traction_twin import LIFTED, feel_tree, pulled_leaving

CASES: dict[str, set[int] | None] = {"neck": None, "link5": {5}, "freed": set()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", choices=sorted(CASES), required=True)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--along", choices=("-x", "+y", "-y"), required=True)
    args = parser.parse_args()

    stations: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = []
    state_camera: dict[str, Any] = {}
    state: dict[str, Any] = {"node": None}

    def on_tick(runner: Any, backend: Any) -> None:
        if state["node"] is None:
            state["node"] = next((n for k, n in runner.runtime.nodes().items()
                                  if k.endswith("under_test")), None)
        node = state["node"]
        if node is None or node.status is not Status.RUNNING:
            return
        if getattr(node, "_phase", None) not in ("settle", "move"):
            return  # lifting or going back: not a tug
        world = backend.twin.world
        state_camera["to_camera"] = backend.twin.camera.to_camera
        scene = runner.runtime.scene
        stations.append((np.array(world.fbf.true_pose_world.position, dtype=np.float64),
                         world.vertex_positions(),
                         None if scene is None else seen_gallbladder(scene)))

    params = {**LIFTED, "along": args.along, "then": []}
    patch = pytest.MonkeyPatch()
    try:
        with tempfile.TemporaryDirectory() as folder:
            run = run_twin(Path(folder), patch, feel_tree(params), max_duration=100.0,
                           seed=args.seed,
                           before=pulled_leaving(CASES[args.case]),  # type: ignore[arg-type]
                           on_tick=on_tick)
    finally:
        patch.undo()
    (end,) = [e for e in run.named("node.end") if str(e["node"]).endswith("under_test")]
    first_forceps, first_vertices, first_seen = stations[0]
    travels = [float(np.linalg.norm(f - first_forceps)) for f, _, _ in stations]
    far = int(np.argmax(travels))
    travel = travels[far]
    forceps, vertices, seen = stations[far]
    u = (forceps - first_forceps) / travel
    moved = (vertices - first_vertices) @ u / travel
    view = "seen: no gallbladder mask"
    if first_seen is not None and seen is not None:
        to_camera = state_camera["to_camera"]
        came = edges_came_along(first_seen, seen,
                                (to_camera(forceps) - to_camera(first_forceps)).reshape(3))
        if came is not None:
            view = f"seen trailing {came[0]:.2f} leading {came[1]:.2f}"
    print(f"{args.case} seed {args.seed} along {args.along}: tug {travel * 1e3:.1f} mm, truth "
          f"p5 {np.percentile(moved, 5):.2f} p50 {np.median(moved):.2f}, {view}; "
          f"{run.outcome}: {end['detail']}")


if __name__ == "__main__":
    main()
