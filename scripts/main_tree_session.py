"""The main job's twin session, as the diagnostic scripts here open it.

`surgex run trees/cholecystectomy_dissection.yaml --config config/run.yaml --autonomy full
--seed N --perception P`, made a :class:`~executive.session.Session` the script can step and
inspect, so the same seed and commit give the same run as the CLI. Imported by
`attachments_left.py` and `keypoint_residuals.py` (run as `python scripts/NAME.py`, which puts
this folder on the import path).
"""

from __future__ import annotations

from pathlib import Path

from executive.config import RunConfig, load_run_config
from executive.session import Session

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
