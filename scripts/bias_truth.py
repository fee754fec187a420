"""Once a second, each arm's kinematic bias as the twin has it against the executive's
estimate: for believed tips far from the truth (docs/status.md, tenth session, builtin 109).

Runs the main tree on one seed as the CLI does (`--config config/run.yaml --autonomy full`) up
to T1 and prints, per arm, the true bias at the control point in the camera frame (true tool
position − `measured_cp`, mm), the visual correction's estimate (mm), whether it has
converged, its sample count, and how far the believed tip (`VisualCorrection.true_tip`) is from
the true one (mm). The twin's bias is rigid in the *tool* frame (`sim/psm.py`), so its camera-
frame translation turns with the tool; the estimate is a camera-frame translation.

    .venv/bin/python scripts/bias_truth.py --seed 109 --perception builtin --to 70
"""

from __future__ import annotations

import argparse

import numpy as np
from main_tree_session import main_tree_session, run_probed, session_arguments

from executive.session import Session

#: the twin's tool per arm, as the main tree's run config mounts them
TOOLS = {"psm1": "pch", "psm2": "fbf"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    session_arguments(parser, start=False)
    parser.add_argument("--every", type=float, default=1.0, help="twin seconds between lines")
    args = parser.parse_args()

    session = main_tree_session(args.seed, args.perception, args.t1)
    truth = session.runtime.extras["ground_truth"]
    last = [-np.inf]

    def probe(session: Session) -> None:
        runtime = session.runtime
        now = runtime.clock.now()
        if now - last[0] < args.every:
            return
        last[0] = now
        line = [f"{now:7.1f}"]
        for arm, tool in TOOLS.items():
            correction = runtime.visual[arm]
            true = truth.instrument_pose(tool).position
            measured = correction.driver.measured_cp_camera().value.position
            estimate = correction.estimator.estimate
            bias = "-" if estimate.bias is None else np.round(estimate.bias * 1e3, 1)
            error = np.linalg.norm(correction.true_tip().position - true) * 1e3
            line.append(f"{arm} true {np.round((true - measured) * 1e3, 1)} estimate {bias} "
                        f"{'converged' if estimate.converged else 'not converged'} "
                        f"n={estimate.samples} believed-tip error {error:.1f}")
        print(" | ".join(line), flush=True)

    run_probed(session, probe, args.t1)

if __name__ == "__main__":
    main()
