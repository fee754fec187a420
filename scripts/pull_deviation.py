"""Per Scene, the boundary deviation perception reads against the twin's true one: for a pull
that will not straighten (docs/status.md, tenth session, builtin seed 124).

Runs the main tree on one seed as the CLI does (`--config config/run.yaml --autonomy full`) up
to T1 and prints, for every new Scene from T0 on, one line: the time, the Scene's
`boundary_deviation` and its boundary point count, the twin's `ground_truth.boundary_deviation()`
(the remaining attachment curve's mean distance from its line) and the grasp tension (N).

    .venv/bin/python scripts/pull_deviation.py --seed 124 --perception builtin --from 18 --to 51
"""

from __future__ import annotations

import argparse

from main_tree_session import each_new_scene, main_tree_session, run_probed, session_arguments

from executive.session import Session
from perception.scene import Scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    session_arguments(parser)
    args = parser.parse_args()

    session = main_tree_session(args.seed, args.perception, args.t1)
    truth = session.runtime.extras["ground_truth"]

    def probe(session: Session, scene: Scene, now: float) -> None:
        read = scene.boundary_deviation
        print(f"{now:7.1f} perceived "
              f"{'-' if read is None else f'{read * 1e3:.2f}'} mm "
              f"({len(scene.boundary_points)} points) true "
              f"{truth.boundary_deviation() * 1e3:.2f} mm tension {truth.grasp_tension:.2f} N",
              flush=True)

    run_probed(session, each_new_scene(args.t0, probe), args.t1)

if __name__ == "__main__":
    main()
