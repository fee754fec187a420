"""``feel_traction`` in the twin: the forceps' load (CRTK ``measured_cf``, the grasp
equalities' force on the jaws) tells a freed sac from one an attachment still holds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sim.executive_backend import SimRunBackend
from tests.safety.test_guards_twin import run_twin
from tests.sim.conftest import grasp_at, grasp_target, pull

#: The set-up's forceps points straight down (tests/sim/conftest.py's DOWN): its tool -x axis
#: is world -y, across the sac and away from the boundary, where the set-up pulled.
FEEL = {"arm": "psm2", "along": "-x", "speed": "5 mm/s"}


#: As the main tree feels: along the pull, then both ways along the sac's long axis (world x,
#: the set-up forceps' tool y).
FEEL3 = {**FEEL, "then": ["+y", "-y"]}


#: As the main tree lifts before it tugs (6 mm off the liver); the set-up's forceps points
#: down, so up is its tool -z.
LIFTED = {**FEEL3, "lift": "6 mm", "lift_along": "-z"}
AS_FELT = pytest.mark.parametrize("params", [FEEL3, LIFTED], ids=["on_the_liver", "lifted"])


def feel_tree(params: dict[str, object] = FEEL3) -> str:
    leaf = {"skill": "feel_traction", "name": "under_test", "params": params}
    return json.dumps({"name": "t", "version": 1,
                       "root": {"timeout": {"duration": "80 s", "child": leaf}}})


def pulled_leaving(keep: set[int] | None) -> object:
    """Grasp mid-sac, pull 10 mm across, then cut every attachment but ``keep`` (None: but
    the firm neck)."""

    def before(backend: SimRunBackend) -> None:
        twin = backend.twin
        grasp_at(twin, grasp_target(twin))
        assert twin.ground_truth.grasped_vertices
        pull(twin, np.array([0.0, -1.0, 0.0]), 0.010)
        kept = set(np.flatnonzero(twin.world.anatomy.firm).tolist()) if keep is None else keep
        for k in range(len(twin.world.attached)):
            if k not in kept:
                twin.world.cut_attachment(k)

    return before


def felt(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, keep: set[int] | None,
         seed: int = 3, params: dict[str, object] = FEEL3) -> dict[str, object]:
    run = run_twin(tmp_path, monkeypatch, feel_tree(params), max_duration=100.0, seed=seed,
                   before=pulled_leaving(keep))  # type: ignore[arg-type]
    (end,) = [e for e in run.named("node.end") if str(e["node"]).endswith("under_test")]
    return {"outcome": run.outcome, **end}


@AS_FELT
def test_a_freed_sac_is_felt_free(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                  params: dict[str, object]) -> None:
    end = felt(tmp_path, monkeypatch, keep=set(), params=params)
    assert end["outcome"] == "succeeded", end
    assert str(end["detail"]).startswith("free: nothing pulls back along -x"), end
    assert "along +y" in str(end["detail"])
    assert "along -y" in str(end["detail"])


@AS_FELT
def test_a_sac_held_by_one_link_is_felt_held(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                             params: dict[str, object]) -> None:
    # the interface's middle, on a slack link
    end = felt(tmp_path, monkeypatch, keep={5}, params=params)
    assert end["outcome"] == "failed", end
    assert str(end["detail"]).startswith("not free along -x: it pulls back more"), end


@AS_FELT
@pytest.mark.parametrize("seed", [4, 6])
def test_the_firm_neck_alone_is_felt_not_free(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              seed: int, params: dict[str, object]) -> None:
    end = felt(tmp_path, monkeypatch, keep=None, seed=seed, params=params)
    assert end["outcome"] == "failed", end
    assert str(end["detail"]).startswith("not free along "), end


def test_the_firm_neck_alone_is_felt_along_the_pull_alone(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Tugged 10 mm along the pull, seed 6's neck, 40 mm and more from the forceps, rose 6 mN
    (0.9 mN/mm) and felt free: the limit the tugs along the boundary were added for. Tugged
    16 mm and judged on its last 6 mm it reads 2.5 mN/mm, not free — by a thin margin over the
    2 mN/mm threshold, so the tree still tugs along the boundary too (docs/skills.md)."""
    end = felt(tmp_path, monkeypatch, keep=None, seed=6, params=FEEL)
    assert end["outcome"] == "failed", end
    assert str(end["detail"]).startswith("not free: it pulls back more"), end


#: As the main tree feels since the twentieth session: a verdict held by the load's slope alone
#: turns free where the seen sac's edges both came along 0.8 of the tug.
CAME_ALONG = {**LIFTED, "came_along": 0.8}


def test_the_firm_neck_is_still_felt_not_free_where_the_sac_must_come_along(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Seed 6's neck, held by the slope alone along the pull (2.7 mN/mm lifted, under 0.1 N of
    rise), pivots the sac about it: the seen sac's edges do not both come along, and the
    verdict stands (scripts/feel_motion_setup.py: trailing 0.43, leading 1.05)."""
    end = felt(tmp_path, monkeypatch, keep=None, seed=6, params=CAME_ALONG)
    assert end["outcome"] == "failed", end
    detail = str(end["detail"])
    assert detail.startswith("not free along -x: it pulls back more"), end
    assert "it did not come along" in detail, end
