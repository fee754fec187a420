"""Where the sac went under each tug of the main tree's feel, by the twin's truth and as the
view saw it, beside the load's verdict (docs/skills.md, "Where the sac goes under the tug").

The feel (`feel_traction`) judges by the forceps' load alone; held-out builtin seed 199 read a
freed sac not free by the load's slope (3.4 mN/mm, a firm neck reads 2.5). This probe asks
whether the sac's motion tells them apart. It runs the main tree on one seed as the CLI does
(`--config config/run.yaml --autonomy full`) up to T1 and, for every tug of every feel, from
the tug's first station to its farthest, prints:

- `truth p5 / p50`: how far the gallbladder's flex vertices moved along the tug, as fractions
  of the forceps' (true) travel: the least-moved 5 % and the median;
- `seen trailing / leading / centroid`: the same for the seen gallbladder (the 3rd and 97th
  percentiles of its mask's 3D points along the tug, and their mean), what a skill could read;
- the load's verdict of the feel (the `traction` blackboard record).

    .venv/bin/python scripts/feel_motion.py --seed 199 --perception builtin --to 180
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from main_tree_session import each_new_scene, main_tree_session, run_probed, session_arguments
from py_trees.common import Status

from executive.session import Session
from perception.scene import Scene
from skills.feel_traction import edges_came_along, seen_gallbladder

FloatArray = npt.NDArray[np.float64]
FEEL_NODE = "feel_for_attachment"


@dataclass
class Station:
    t: float
    forceps: FloatArray  # true forceps tip, camera frame
    vertices: FloatArray  # the flex vertices, camera frame
    seen: FloatArray | None  # the seen gallbladder's 3D points


@dataclass
class Tug:
    feel: int
    axis: str
    direction: FloatArray
    attached: int
    stations: list[Station] = field(default_factory=list)


def _fraction(moved: float, travel: float) -> str:
    return f"{moved / travel:5.2f}"


def _report(tug: Tug) -> str:
    first = tug.stations[0]
    travels = [float(np.linalg.norm(s.forceps - first.forceps)) for s in tug.stations]
    far = tug.stations[int(np.argmax(travels))]
    travel = max(travels)
    head = (f"feel {tug.feel} along {tug.axis:>3} (attached {tug.attached:2d}) "
            f"tug {travel * 1e3:4.1f} mm")
    if travel < 1e-3:
        return head + ": no travel"
    u = (far.forceps - first.forceps) / travel
    moved = (far.vertices - first.vertices) @ u
    out = (f"{head}  truth p5 {_fraction(float(np.percentile(moved, 5)), travel)} "
           f"p50 {_fraction(float(np.median(moved)), travel)}")
    came = (None if first.seen is None or far.seen is None
            else edges_came_along(first.seen, far.seen, far.forceps - first.forceps))
    if came is not None and first.seen is not None and far.seen is not None:
        centroid = float((far.seen.mean(axis=0) - first.seen.mean(axis=0)) @ u)
        out += (f"  seen trailing {came[0]:5.2f} leading {came[1]:5.2f}"
                f" centroid {_fraction(centroid, travel)}")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    session_arguments(parser, start=False)
    args = parser.parse_args()

    session = main_tree_session(args.seed, args.perception, args.t1)
    truth = session.runtime.extras["ground_truth"]
    world, camera = truth._world, truth._camera
    tugs: list[Tug] = []
    verdicts: list[dict[str, Any]] = []
    state: dict[str, Any] = {"node": None, "feels": 0, "running": False}

    def probe(session: Session, scene: Scene, now: float) -> None:
        if state["node"] is None:
            state["node"] = next((n for k, n in session.runtime.nodes().items()
                                  if k.endswith(FEEL_NODE)), None)
        node = state["node"]
        if node is None:
            return
        running = node.status is Status.RUNNING
        if running and not state["running"]:
            state["feels"] += 1
        if not running and state["running"]:
            record = session.runtime.blackboard.read("traction")
            verdicts.append(dict(record) if isinstance(record, dict) else {})
        state["running"] = running
        phase = getattr(node, "_phase", None)
        if not running or phase not in ("settle", "move") or not hasattr(node, "_axes"):
            return
        axis = node._axes[node._axis]
        if not tugs or (tugs[-1].feel, tugs[-1].axis) != (state["feels"], axis):
            tugs.append(Tug(state["feels"], axis, np.asarray(node._direction, dtype=np.float64),
                            int(np.count_nonzero(world.attached))))
        tugs[-1].stations.append(Station(
            now, np.asarray(truth.instrument_pose("fbf").position, dtype=np.float64),
            camera.to_camera(world.vertex_positions()).reshape(-1, 3), seen_gallbladder(scene)))

    run_probed(session, each_new_scene(0.0, probe), args.t1)
    for tug in tugs:
        print(_report(tug))
    for k, record in enumerate(verdicts, start=1):
        keys = ("free", "along", "rise_n", "stiffness_n_per_m", "tug_mm")
        print(f"feel {k}: " + ", ".join(f"{key} {record.get(key)}" for key in keys))


if __name__ == "__main__":
    main()
