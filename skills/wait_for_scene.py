"""``wait_for_scene``: wait (without commanding anything) for a usable Scene.

SUCCESS once the tick's Scene is at most ``max_age`` old and has at least ``min_points``
finite boundary points — at once if it already does. With ``new: true`` only a Scene captured
after the skill started counts (after a recovery motion, a frame from before it shows the
tissue as it was). Commands nothing and never fails by itself: the tree's ``timeout`` decides
how long to wait, and its failure then says what was last seen (the skill's end reason).
"""

from __future__ import annotations

from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from executive.skill import Skill
from executive.tree.units import Duration
from skills.scene_checks import DEFAULT_MAX_SCENE_AGE, finite_points, scene_problem


class WaitForSceneParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    max_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)
    min_points: int = Field(default=5, ge=0, description="finite boundary points needed")
    new: bool = Field(default=False, description="only a Scene captured after the start")


class WaitForScene(Skill[WaitForSceneParams]):
    """Poll the Scene each tick until it is fresh and has enough boundary points."""

    Params = WaitForSceneParams

    def on_start(self) -> None:
        self._since = self.now()
        # The base reports ``_reason`` as the end detail: while waiting it says what for, so a
        # timeout above this node ends with what was last seen.
        self._reason = "no Scene seen yet"

    def on_tick(self) -> Status:
        scene = self.scene
        problem = scene_problem(scene, self.now(), self.params.max_age)
        if problem is not None or scene is None:
            self._reason = f"waiting: {problem}"
            return Status.RUNNING
        if self.params.new and scene.stamp <= self._since:
            self._reason = "waiting for a Scene captured after the start"
            return Status.RUNNING
        points = int(finite_points(scene.boundary_points).shape[0])
        if points < self.params.min_points:
            self._reason = f"waiting: {points} boundary points < {self.params.min_points}"
            return Status.RUNNING
        return self.succeed(f"Scene {scene.age(self.now()) * 1e3:.0f} ms old with "
                            f"{points} boundary points")
