"""Per Scene, each keypoint track's error against the twin's truth and what the visual
correction makes of it: for the vision/kinematics monitor's faults (docs/status.md, ninth
evaluation, "Misread keypoints under the monitor").

Runs the main tree on one seed as the CLI does (`--config config/run.yaml --autonomy full`)
up to T1 and prints, for every new Scene from T0 on, one line: the time, the correction's
residual (|tracked − kinematic|, mm) and the Scene it belongs to, the estimated bias (mm), the
suspect keypoints and those on probation, and each track as NAME:STATE ERROR (state l/t/c/o:
lost, tentative, confirmed, coasting; error in mm against `ground_truth.keypoints_3d()`).

    .venv/bin/python scripts/keypoint_residuals.py --seed 109 --arm psm2 --instrument fbf \\
        --perception builtin --from 45 --to 49.1
"""

from __future__ import annotations

import argparse

import numpy as np
from main_tree_session import each_new_scene, main_tree_session, run_probed, session_arguments

from executive.session import Session
from perception.scene import KEYPOINTS, Instrument, Scene, TrackState

#: one letter per track state (coasting and confirmed share their first)
_LETTER = {TrackState.LOST: "l", TrackState.TENTATIVE: "t", TrackState.CONFIRMED: "c",
           TrackState.COASTING: "o"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    session_arguments(parser)
    parser.add_argument("--arm", default="psm1")
    parser.add_argument("--instrument", default="pch", choices=[i.value for i in Instrument])
    args = parser.parse_args()

    session = main_tree_session(args.seed, args.perception, args.t1)
    truth = session.runtime.extras["ground_truth"]
    names = list(KEYPOINTS[Instrument(args.instrument)])

    def probe(session: Session, scene: Scene, now: float) -> None:
        true_points = truth.keypoints_3d()[args.instrument]
        correction = session.runtime.visual[args.arm]
        residual = correction.last_residual
        bias = correction.estimator.estimate.bias
        estimate = scene.instruments.get(args.instrument)
        tracks = [] if estimate is None else [
            f"{name}:{_LETTER[track.state]}"
            f"{np.linalg.norm(track.position - true_points[names.index(name)]) * 1e3:.1f}"
            for name, track in estimate.tracks.items()]
        print(f"{now:7.1f} residual "
              f"{'-' if residual is None else f'{np.linalg.norm(residual) * 1e3:.1f}'} mm "
              f"(Scene {correction.last_residual_stamp}) bias "
              f"{'-' if bias is None else np.round(bias * 1e3, 1)} mm "
              f"suspect {sorted(correction.suspect)} probation {sorted(correction.probation)} | "
              f"{' '.join(tracks)}", flush=True)

    run_probed(session, each_new_scene(args.t0, probe), args.t1)

if __name__ == "__main__":
    main()
