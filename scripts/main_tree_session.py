"""The main job's twin session, as the diagnostic scripts here open it.

`surgex run trees/cholecystectomy_dissection.yaml --config config/run.yaml --autonomy full
--seed N --perception P`, made a :class:`~executive.session.Session` the script can step and
inspect, so the same seed and commit give the same run as the CLI. Imported by
`attachments_left.py`, `keypoint_residuals.py`, `pull_deviation.py` and `bias_truth.py` (run as
`python scripts/NAME.py`, which puts this folder on the import path).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

from executive.config import RunConfig, load_run_config
from executive.session import Session
from perception.scene import Scene

ROOT = Path(__file__).resolve().parents[1]


def main_tree_session(seed: int, perception: str, max_duration: float,
                      out: Path | None = None) -> Session:
    """The session of the main tree on ``seed`` with ``perception`` (oracle or builtin),
    bounded to ``max_duration`` twin seconds; with ``out``, its audit log goes there
    (overwritten)."""
    config = load_run_config(ROOT / "config/run.yaml")
    data = config.model_dump()
    data.update(autonomy="full", max_duration=max_duration)
    data["backend"]["options"]["perception"] = perception
    return Session.create(ROOT / "trees/cholecystectomy_dissection.yaml",
                          RunConfig.model_validate(data), seed=seed, out=out,
                          overwrite=out is not None)


def run_probed(session: Session, probe: Callable[[Session], None], max_duration: float) -> None:
    """Run ``session`` up to ``max_duration`` twin seconds, calling ``probe(session)`` after
    every tick (after the metrics' own hook, which it keeps), then close it."""
    metrics_hook = session.runner.on_tick

    def on_tick(runner: Any) -> None:
        if metrics_hook is not None:
            metrics_hook(runner)
        probe(session)

    session.runner.on_tick = on_tick
    session.runner.run(max_duration=max_duration)
    session._close()


def each_new_scene(t0: float, probe: Callable[[Session, Scene, float], None]
                   ) -> Callable[[Session], None]:
    """A probe for :func:`run_probed` that calls ``probe(session, scene, now)`` once per new
    Scene from twin time ``t0`` on."""
    seen: list[float] = []

    def on_tick(session: Session) -> None:
        now = session.runtime.clock.now()
        scene = session.runtime.scene
        if scene is None or now < t0 or (seen and scene.stamp == seen[-1]):
            return
        seen.append(scene.stamp)
        probe(session, scene, now)

    return on_tick


def session_arguments(parser: argparse.ArgumentParser, *, start: bool = True) -> None:
    """The arguments every probe takes: ``--seed``, ``--perception``, ``--to`` (twin seconds)
    and, with ``start``, ``--from``."""
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--perception", default="builtin", choices=("oracle", "builtin"))
    if start:
        parser.add_argument("--from", dest="t0", type=float, default=0.0, help="twin seconds")
    parser.add_argument("--to", dest="t1", type=float, required=True, help="twin seconds")
