"""The dissection task's conditions: boundary state and the energy interlocks.

Each is a :class:`~executive.conditions.Condition`: a predicate over the runtime, re-checked by
guards on every tick, returning the values it decided on so a trip in the audit log says why.

* ``boundary_linear(max_deviation)`` — the boundary is nearly straight; a re-tensioning
  decision (``selector: [boundary_linear, pull_until_linear]``).
* ``separated(min_points, frames, traction_key, dissected)`` — the gallbladder is off the
  liver: the Scene has had fewer than ``min_points`` boundary points for ``frames`` consecutive
  Scenes, none of them with more than ``max_occluded`` of the gallbladder's contour hidden by
  instruments; with ``dissected``, by the dissection map instead (:mod:`skills.dissection_map`):
  fewer than ``min_points`` boundary points that may still be attached, and every point of the
  attached map that energy has not been over bare (no gallbladder, no instrument there); never
  while the gallbladder runs out of the image (what lies beyond may be attached), unless the
  map was made with both ends of the interface in view; or,
  with ``traction_key``, the last traction check (:mod:`skills.traction_check`) found the edge
  free; or, where that verdict was felt (:mod:`skills.feel_traction`: nothing pulls the forceps
  back), free while the map shows no boundary that may be attached.
* ``attached_boundary(min_points, dissected, clear_of)`` — the fresh Scene shows at least
  ``min_points`` boundary points that may still be attached: something left to cut; with
  ``clear_of``, that many of them ``clearance`` clear of that arm's tool (where a round can
  start).
* ``grasp_away_clear(end_margin, min_away)`` — the Scene's skeleton offers a grasp that far
  from what is left to cut (``approach``'s ``grasp_away``): a regrasp there is worth letting go.
* ``tip_near_boundary(arm, max_distance)`` — DESIGN §8.7: the hook's tip within 2 mm of the
  boundary polyline (of the last ``recent`` seconds of Scenes: cutting removes the boundary
  under the hook).
* ``hook_clear_of_forceps(min_distance)`` — DESIGN §8.7: the hook at least 5 mm from the
  forceps (energy through the hook into the forceps would burn what the forceps hold).
* ``in_workspace(arm, margin)`` — DESIGN §8.4: the tool is inside the workspace envelope.
* ``holding(arm)`` — the jaws hold tissue (not closed fully with no effort, the look of a
  slipped or torn grasp, :func:`skills.jaw.grasp_lost`): a re-grasp decision.

Positions of tools are *true* positions: the arm's kinematics plus the bias that vision
estimated (``Runtime.visual``), or raw kinematics where the run has no correction.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from executive.conditions import Condition, ConditionResult
from executive.runtime import Runtime
from executive.tree.units import Angle, Duration, Length
from perception.scene import Scene, TrackState
from skills.boundary_targets import clear_of, distance_to_boundary
from skills.dissection_map import (
    AttachedEvidence,
    BareWatch,
    DissectedParams,
    DissectionMap,
    away_grasp,
    dissection_of,
    look_up,
    remaining_mask,
)
from skills.jaw import grasp_lost, jaw_age_problem, read_driver_jaw
from skills.scene_checks import (
    DEFAULT_MAX_SCENE_AGE,
    finite_points,
    gallbladder_cut_off,
    scene_problem,
)

FloatArray = npt.NDArray[np.float64]


class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def true_tip(runtime: Runtime, arm: str) -> FloatArray | None:
    """The arm's tool point in the camera frame, visually corrected where the run can."""
    driver = runtime.arms.get(arm)
    if driver is None:
        return None
    correction = runtime.visual.get(arm)
    pose = driver.measured_cp_camera().value if correction is None else correction.true_tip()
    return np.asarray(pose.position, dtype=np.float64)


def _fresh(runtime: Runtime, max_age: float) -> tuple[Scene | None, str | None]:
    scene = runtime.scene
    return scene, scene_problem(scene, runtime.clock.now(), max_age)


# ---------------------------------------------------------------------------- boundary_linear


class BoundaryLinearParams(_Params):
    max_deviation: Length = Field(default=0.0005, gt=0)
    max_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)


class BoundaryLinear(Condition[BoundaryLinearParams]):
    """The fresh Scene's boundary deviation is below ``max_deviation``."""

    Params = BoundaryLinearParams

    def check(self, runtime: Runtime) -> ConditionResult:
        scene, problem = _fresh(runtime, self.params.max_age)
        if problem is not None or scene is None:
            return ConditionResult(False, str(problem))
        deviation = scene.boundary_deviation
        if deviation is None or not math.isfinite(deviation):
            return ConditionResult(False, "no boundary deviation in the Scene")
        values = {"deviation_mm": deviation * 1e3,
                  "max_deviation_mm": self.params.max_deviation * 1e3}
        if deviation >= self.params.max_deviation:
            return ConditionResult(
                False, f"deviation {deviation * 1e3:.2f} mm ≥ "
                f"{self.params.max_deviation * 1e3:.2f} mm", values)
        return ConditionResult(True, values=values)


# ---------------------------------------------------------------------------------- separated


class SeparatedParams(_Params):
    min_points: int = Field(default=5, ge=1)
    frames: int = Field(default=3, ge=1, le=100)
    max_occluded: float = Field(
        default=0.05, ge=0.0, le=1.0,
        description="a Scene with more of the gallbladder's contour hidden by instruments is "
                    "no evidence of separation")
    traction_key: str | None = Field(
        default=None,
        description="blackboard key of a traction check's verdict; a free one is separation")
    dissected: DissectedParams | None = Field(
        default=None,
        description="decide by the dissection map where the tree has one (skills.dissection_map)")
    confirm_by_feel: bool = Field(
        default=False,
        description="with `traction_key`: what the view shows counts only once this sac has "
                    "been felt free (a load verdict since the last cut)")
    max_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)

    @model_validator(mode="after")
    def _feel_needs_its_key(self) -> SeparatedParams:
        if self.confirm_by_feel and self.traction_key is None:
            raise ValueError("confirm_by_feel needs traction_key: where the feel's verdict is")
        return self


class Separated(Condition[SeparatedParams]):
    """Fewer than ``min_points`` boundary points in ``frames`` consecutive Scenes, or a free tug.

    The count runs over the distinct Scenes (by capture stamp) this condition is shown: under
    a guard or in a polling node that is every Scene; as a ``repeat``'s ``until`` it is one per
    pass. A stale Scene is never evidence of separation (perception may simply have stopped).

    A free gallbladder's edge still lies beside the liver, so a Scene can keep showing a
    "boundary" after the last attachment is cut (twin seed 28); with ``traction_key`` the last
    traction check's verdict counts too: the edge followed a tug of the forceps.
    """

    Params = SeparatedParams

    def __init__(self, params: SeparatedParams | None = None) -> None:
        super().__init__(params)
        self._count = 0
        self._last_stamp: float | None = None
        self._watch = BareWatch()

    def check(self, runtime: Runtime) -> ConditionResult:
        tug = self._traction(runtime)
        felt = tug is not None and tug.get("by") == "load"
        if tug is not None and tug.get("free") is True and not felt:
            return ConditionResult(True, values={"traction": dict(tug)})
        scene, problem = _fresh(runtime, self.params.max_age)
        if problem is not None or scene is None:
            return ConditionResult(False, str(problem), {"frames": self._count})
        points = int(finite_points(scene.boundary_points).shape[0])
        hidden = float(scene.quality.occluded_contour_fraction)
        evidence: AttachedEvidence | None = None
        dissection: DissectionMap | None = None
        if self.params.dissected is not None:
            dissection = dissection_of(runtime)
            view = (None if dissection is None
                    else look_up(scene, dissection, self.params.dissected))
            if dissection is not None and view is not None:
                evidence = self._watch.update(dissection, view)
        if evidence is not None:
            # The free edge still lies beside the liver (twin seed 28: 120-270 boundary points
            # for 100 s after the last cut), so the map decides: nothing that may be attached
            # shows as boundary, and where the boundary was attached and not cut over the liver
            # was seen bare since the last energy (an attachment perception does not report as
            # boundary still shows as gallbladder there; one an instrument hides is unknown).
            # And the edge has left where it was attached, cut over or not: the trace is where
            # the executive believed the hook was. Uncorrected, 5 mm of bias put it beside the
            # boundary, energy cut nothing, and the trace counted the whole boundary as cut
            # (seed 60, --no-visual-correction: "separated" at 9 %).
            # A few covered points are allowed when nothing else shows attachment: with every
            # attachment cut the freed edge settled within the 3 mm margin of 3 of 15 uncut
            # points and stayed there (seed 75, --bias-mm 5: 23 passes, never separated).
            # And a point or two unseen: the instrument whose pixels lie within the 3 mm margin
            # of so few map points lies beside the map's end, not over an attachment (an
            # attachment's stretch spans several), and it may never move off (oracle seed 87,
            # seventh evaluation: every attachment cut, 1 of 114 uncut map points never seen
            # clear of instruments, 40 passes and never called separated).
            dissected = self.params.dissected
            allowed = 0 if dissected is None else dissected.max_covered
            unseen = 0 if dissected is None else dissected.max_unseen
            gone = (evidence.remaining < self.params.min_points
                    and evidence.bare_but(allowed, unseen)
                    and evidence.in_place < self.params.min_points)
        else:
            # A boundary the instruments hide is not a boundary gone: twin seed 11 "separated"
            # with four attachments left, beside the forceps and the hook, the rest beside bed.
            gone = points < self.params.min_points and hidden <= self.params.max_occluded
        # What lies beyond the image's edge cannot be seen bare (twin seed 65: the neck's
        # attachment lay below the image, outside the map, and the run was called separated).
        # Unless the map was made with both ends of the interface inside the image: then every
        # attachment was mapped, and what reaches the image's edge now is organ that moved or
        # was never attached (oracle seeds 87 and 90, builtin 87: every attachment cut, the
        # freed sac at the image's edge, 40 passes and never called separated).
        cut_off = gallbladder_cut_off(scene)
        excused = evidence is not None and dissection is not None and dissection.interface_in_view
        gone = gone and (cut_off == 0 or excused)
        # Felt free (skills.feel_traction): nothing pulls the forceps back, beyond the image's
        # edge or under the sac either. That stands in for seeing the liver bare where the sac
        # now lies, not for the view: boundary that may be attached (not cut over) must still
        # show nowhere, or the rounds go on. A freed edge still lying where it was attached
        # and cut over is no objection here (builtin twin seed 152: felt free twice, 106 such
        # points, 40 passes): that rule guards the trace, which the load does not need.
        # And only the feel of this sac: once energy has gone somewhere new since, the view
        # had shown attached boundary after it (builtin seed 30 felt free along the pull at
        # 102 s with the neck holding; the rounds then cut on), so it is felt again.
        if (felt and tug is not None and tug.get("free") is True and evidence is not None
                and dissection is not None and tug.get("cut") == int(dissection.cut.shape[0])
                and evidence.remaining < self.params.min_points):
            return ConditionResult(True, values={
                "traction": dict(tug), "attached_points": evidence.remaining,
                "boundary_in_place": evidence.in_place})
        if self._last_stamp is None or scene.stamp > self._last_stamp:
            self._last_stamp = scene.stamp
            self._count = self._count + 1 if gone else 0
        values: dict[str, Any] = {"boundary_points": points, "frames": self._count,
                                  "occluded_contour_fraction": round(hidden, 3),
                                  "gallbladder_at_image_edge_px": cut_off}
        if evidence is not None:
            values.update(attached_points=evidence.remaining, uncut_mapped=evidence.uncut,
                          uncut_unseen=evidence.unseen, uncut_covered=evidence.covered,
                          boundary_in_place=evidence.in_place)
        if self._count >= self.params.frames:
            # With confirm_by_feel the view is not enough: an attachment whose strand
            # perception never shows can hold where the map's points are seen bare (builtin
            # strand 189 and 190, held out in the seventeenth session: seen separated, the firm
            # neck holding 50 mm from the jaws; 189's feel had just read it held at 0.41 N).
            # A free feel of this sac (since the last cut) confirms it.
            current = tug is not None and (
                dissection is None or tug.get("cut") == int(dissection.cut.shape[0]))
            if (not self.params.confirm_by_feel
                    or (felt and current and tug is not None and tug.get("free") is True)):
                return ConditionResult(True, values=values)
            values["felt"] = tug.get("free") if current and tug is not None else None
            return ConditionResult(
                False, "seen separated, not felt free since the last cut"
                + (" (felt not free)" if values["felt"] is False else ""), values)
        if cut_off and not excused:
            return ConditionResult(
                False, f"the gallbladder runs out of the image ({cut_off} px at its edge): "
                "what lies beyond may still be attached", values)
        if evidence is not None:
            return ConditionResult(
                False, f"{evidence.remaining} boundary points may still be attached "
                f"({evidence.in_place} where the boundary was attached, cut over or not); of "
                f"{evidence.uncut} mapped attached points not cut over, {evidence.unseen} not "
                f"seen clear of instruments since the last energy and {evidence.covered} under "
                f"gallbladder when last seen; separated in {self._count} of "
                f"{self.params.frames} consecutive Scenes", values)
        hidden_note = (f"; {100 * hidden:.0f} % of the contour hidden by instruments"
                       if hidden > self.params.max_occluded else "")
        if felt and tug is not None:
            held = f"; the last tug felt it {'free' if tug.get('free') else 'not free'}"
        elif tug is not None:
            held = f"; the last tug found it held ({tug.get('fraction')} of the tug)"
        elif self.params.traction_key is not None:
            held = f"; no traction verdict under {self.params.traction_key!r} yet"
        else:
            held = ""

        return ConditionResult(
            False, f"{points} boundary points{hidden_note}; fewer than {self.params.min_points} "
            f"in {self._count} of {self.params.frames} consecutive Scenes{held}", values)

    def _traction(self, runtime: Runtime) -> dict[str, Any] | None:
        """The traction verdict on the blackboard, or None (no key, none written yet)."""
        key = self.params.traction_key
        if key is None or key not in runtime.blackboard.keys:
            return None  # no traction check in this tree (yet): the Scenes decide alone
        value = runtime.blackboard.read(key)
        return dict(value) if isinstance(value, dict) else None


# -------------------------------------------------------------------------- attached_boundary


class AttachedBoundaryParams(_Params):
    min_points: int = Field(default=5, ge=1)
    dissected: DissectedParams = Field(default_factory=DissectedParams)
    clear_of: str | None = Field(
        default=None,
        description="count only points at least `clearance` from this arm's tool (its true "
                    "tip and tracked keypoints): where a round may start (approach's clear_of)")
    clearance: Length = Field(default=0.008, gt=0, le=0.03)
    max_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)


class AttachedBoundary(Condition[AttachedBoundaryParams]):
    """The fresh Scene shows at least ``min_points`` boundary points that may still be
    attached, by the dissection map; without a map, every boundary point counts.

    With ``clear_of``, only those at least ``clearance`` from that arm's tool count: the
    ``approach`` to a round's start keeps its start as far from the forceps (``clear_of:
    psm2, clearance: 8 mm`` in ``dissect_round.yaml``), so when this fails with attached
    points left, they all lie beside the forceps and no round can start until it moves.
    """

    Params = AttachedBoundaryParams

    def check(self, runtime: Runtime) -> ConditionResult:
        p = self.params
        scene, problem = _fresh(runtime, p.max_age)
        if problem is not None or scene is None:
            return ConditionResult(False, str(problem))
        points = finite_points(scene.boundary_points)
        attached = points[remaining_mask(points, dissection_of(runtime), p.dissected)]
        values: dict[str, Any] = {"boundary_points": int(points.shape[0]),
                                  "attached_points": int(attached.shape[0])}
        if p.clear_of is None:
            left = int(attached.shape[0])
            if left < p.min_points:
                return ConditionResult(
                    False, f"{left} of {points.shape[0]} boundary points may still be attached "
                    f"(< {p.min_points}); the rest cut over or moved off", values)
            return ConditionResult(True, values=values)
        if p.clear_of not in runtime.arms:
            return ConditionResult(False, f"arm {p.clear_of!r} is not configured", values)
        tool = tool_points(runtime, p.clear_of, _instrument(runtime, p.clear_of), p.max_age)
        clear = int(clear_of(attached, tool, p.clearance).shape[0])
        values["clear_points"] = clear
        if clear < p.min_points:
            return ConditionResult(
                False, f"{clear} of {attached.shape[0]} boundary points that may still be "
                f"attached lie {p.clearance * 1e3:.0f} mm clear of {p.clear_of} "
                f"(< {p.min_points})", values)
        return ConditionResult(True, values=values)


def _instrument(runtime: Runtime, arm: str) -> str:
    """The instrument ``arm`` carries: its visual correction's, else the mounted tool."""
    correction = runtime.visual.get(arm)
    if correction is not None:
        return str(correction.instrument)
    return str(runtime.arms[arm].arm.tool)


# ---------------------------------------------------------------------------- grasp_away_clear


class GraspAwayClearParams(_Params):
    dissected: DissectedParams = Field(default_factory=DissectedParams)
    end_margin: Length = Field(default=0.005, ge=0, le=0.03)
    min_away: Length = Field(default=0.015, gt=0, le=0.05)
    max_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)


class GraspAwayClear(Condition[GraspAwayClearParams]):
    """The fresh Scene's skeleton has a grasp ``min_away`` from what is left to cut
    (:func:`skills.dissection_map.away_grasp`, as ``approach``'s ``grasp_away`` target reads
    it): checked *before* the forceps lets go to grasp there, so a sac that offers no such
    grasp is not released for nothing (the ``fossa`` twin, oracle seed 2004: four regrasps
    let go, found no grasp 15 mm away and grasped beside what was left again)."""

    Params = GraspAwayClearParams

    def check(self, runtime: Runtime) -> ConditionResult:
        p = self.params
        scene, problem = _fresh(runtime, p.max_age)
        if problem is not None or scene is None:
            return ConditionResult(False, str(problem))
        away = away_grasp(scene, dissection_of(runtime), p.dissected, end_margin=p.end_margin,
                          min_away=p.min_away)
        values = {"clearance_mm": away.clearance * 1e3, "min_away_mm": p.min_away * 1e3}
        if away.point is None:
            return ConditionResult(False, f"no grasp away from what is left: {away.reason}",
                                   values)
        return ConditionResult(True, values=values)


# -------------------------------------------------------------------------- tip_near_boundary


class TipNearBoundaryParams(_Params):
    arm: str
    max_distance: Length = Field(default=0.002, gt=0)
    max_gap: Length = Field(default=0.003, gt=0,
                            description="boundary points further apart are not joined")
    recent: Duration = Field(
        default=0.5, ge=0, le=2.0,
        description="boundary seen this long before the newest Scene still counts",
    )
    max_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)


class TipNearBoundary(Condition[TipNearBoundaryParams]):
    """The arm's (true) tool point is within ``max_distance`` of the boundary.

    Cutting removes the boundary where the hook is: the attachment under it is released and the
    Scene's boundary then starts a point further on. So the distance is measured to the
    boundary of every Scene captured within ``recent`` of the newest one (each Scene's
    polyline on its own), not only to the newest: tissue that *was* boundary half a second ago
    is where the hook is meant to be. ``recent: 0`` uses the newest Scene alone. The newest
    Scene must be fresh.
    """

    Params = TipNearBoundaryParams

    def __init__(self, params: TipNearBoundaryParams | None = None) -> None:
        super().__init__(params)
        self._seen: deque[tuple[float, FloatArray]] = deque()

    def check(self, runtime: Runtime) -> ConditionResult:
        scene, problem = _fresh(runtime, self.params.max_age)
        if problem is not None or scene is None:
            return ConditionResult(False, str(problem), {"arm": self.params.arm})
        tip = true_tip(runtime, self.params.arm)
        if tip is None:
            return ConditionResult(False, f"arm {self.params.arm!r} is not configured")
        if not self._seen or scene.stamp > self._seen[-1][0]:
            self._seen.append((scene.stamp, finite_points(scene.boundary_points)))
        while self._seen and self._seen[0][0] < scene.stamp - self.params.recent:
            self._seen.popleft()
        distance = min(
            distance_to_boundary(points, tip, max_gap=self.params.max_gap)
            for _, points in self._seen
        )
        values = {"arm": self.params.arm, "distance_mm": distance * 1e3,
                  "max_distance_mm": self.params.max_distance * 1e3,
                  "scenes": len(self._seen)}
        if not math.isfinite(distance):
            return ConditionResult(False, "no boundary in the recent Scenes", values)
        if distance > self.params.max_distance:
            return ConditionResult(
                False, f"{self.params.arm} tip {distance * 1e3:.2f} mm from the boundary > "
                f"{self.params.max_distance * 1e3:.2f} mm", values)
        return ConditionResult(True, values=values)


# ---------------------------------------------------------------------- hook_clear_of_forceps


class HookClearOfForcepsParams(_Params):
    min_distance: Length = Field(default=0.005, gt=0)
    hook_arm: str = "psm1"
    forceps_arm: str = "psm2"
    hook_instrument: str = "pch"
    forceps_instrument: str = "fbf"
    use_tracks: bool = Field(default=True, description="also every tracked keypoint pair")
    max_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)


def _tracked_points(scene: Scene, instrument: str) -> list[FloatArray]:
    estimate = scene.instruments.get(instrument)
    if estimate is None:
        return []
    return [
        np.asarray(track.position, dtype=np.float64)
        for track in estimate.tracks.values()
        if track.state in (TrackState.CONFIRMED, TrackState.COASTING)
        and np.all(np.isfinite(track.position))
    ]


def tool_points(runtime: Runtime, arm: str, instrument: str, max_age: float) -> FloatArray:
    """(K, 3) points of ``arm``'s tool: its true control point and, from a fresh Scene, every
    tracked keypoint of ``instrument`` -- what :class:`HookClearOfForceps` measures between."""
    points = []
    tip = true_tip(runtime, arm)
    if tip is not None:
        points.append(tip)
    scene, problem = _fresh(runtime, max_age)
    if problem is None and scene is not None:
        points += _tracked_points(scene, instrument)
    return np.asarray(points, dtype=np.float64).reshape(-1, 3)


class HookClearOfForceps(Condition[HookClearOfForcepsParams]):
    """The hook is at least ``min_distance`` from the forceps.

    Measured between the two tools' (true) control points and, from a fresh Scene with
    ``use_tracks``, between every tracked keypoint of one and of the other: the smallest
    distance decides, so a jaw tip near the hook's shaft counts too.
    """

    Params = HookClearOfForcepsParams

    def check(self, runtime: Runtime) -> ConditionResult:
        p = self.params
        hook = true_tip(runtime, p.hook_arm)
        forceps = true_tip(runtime, p.forceps_arm)
        if hook is None or forceps is None:
            missing = p.hook_arm if hook is None else p.forceps_arm
            return ConditionResult(False, f"arm {missing!r} is not configured")
        if p.use_tracks:
            hooks = tool_points(runtime, p.hook_arm, p.hook_instrument, p.max_age)
            jaws = tool_points(runtime, p.forceps_arm, p.forceps_instrument, p.max_age)
        else:
            hooks, jaws = hook.reshape(1, 3), forceps.reshape(1, 3)
        distance = float(np.linalg.norm(hooks[:, None, :] - jaws[None, :, :], axis=2).min())
        values: dict[str, Any] = {"distance_mm": distance * 1e3,
                                  "min_distance_mm": p.min_distance * 1e3,
                                  "points": [len(hooks), len(jaws)]}
        if distance < p.min_distance:
            return ConditionResult(
                False, f"hook {distance * 1e3:.2f} mm from the forceps < "
                f"{p.min_distance * 1e3:.2f} mm", values)
        return ConditionResult(True, values=values)


# ------------------------------------------------------------------------------- in_workspace


class InWorkspaceParams(_Params):
    arm: str
    margin: Length = Field(default=0.0, ge=0, description="distance kept from the faces")


class InWorkspace(Condition[InWorkspaceParams]):
    """The arm's (true) tool point lies inside its workspace envelope, ``margin`` inside it.

    The driver refuses every *target* outside the envelope (DESIGN §8.4); this guard catches a
    tool that is already outside it (dragged by tissue, a bad registration) before a skill
    starts from there.
    """

    Params = InWorkspaceParams

    def check(self, runtime: Runtime) -> ConditionResult:
        driver = runtime.arms.get(self.params.arm)
        tip = true_tip(runtime, self.params.arm)
        if driver is None or tip is None:
            return ConditionResult(False, f"arm {self.params.arm!r} is not configured")
        envelope = driver.limits.workspace
        low = np.asarray(envelope.min_xyz) + self.params.margin
        high = np.asarray(envelope.max_xyz) - self.params.margin
        inside = bool(np.all(np.isfinite(tip)) and np.all(tip >= low) and np.all(tip <= high))
        values = {"arm": self.params.arm, "tip_mm": [round(float(v) * 1e3, 1) for v in tip]}
        if not inside:
            return ConditionResult(
                False, f"{self.params.arm} tip {values['tip_mm']} mm outside the workspace "
                f"envelope (margin {self.params.margin * 1e3:.1f} mm)", values)
        return ConditionResult(True, values=values)


# ------------------------------------------------------------------------------------ holding


class HoldingParams(_Params):
    arm: str
    closed_below: Angle = Field(default=math.radians(5.0),
                                description="jaw at or below this with no effort: nothing held")
    min_effort: float = Field(default=0.1, gt=0, description="N·m of squeeze that shows a hold")
    max_age: Duration = Field(default=0.1, gt=0, description="jaw reading at most this old")


class Holding(Condition[HoldingParams]):
    """The arm's jaws hold tissue: the same rule ``grasp`` and ``pull_until_linear`` use.

    A grasp that slipped or tore during the rounds leaves the forceps closed on nothing; the
    dissection tree checks this before each round and grasps again rather than re-tensioning
    with empty jaws (twin seed 12: every later round failed at once on "grasp lost").
    """

    Params = HoldingParams

    def check(self, runtime: Runtime) -> ConditionResult:
        driver = runtime.arms.get(self.params.arm)
        if driver is None:
            return ConditionResult(False, f"arm {self.params.arm!r} is not configured")
        reading = read_driver_jaw(driver)
        values = {"arm": self.params.arm, "jaw_deg": round(math.degrees(reading.angle), 2),
                  "effort_nm": round(reading.effort, 4)}
        stale = jaw_age_problem(reading, runtime.clock.now(), self.params.max_age)
        if stale is not None:
            return ConditionResult(False, f"cannot tell the grasp: {stale}", values)
        if grasp_lost(reading, self.params.closed_below, self.params.min_effort):
            return ConditionResult(False, f"{self.params.arm} holds nothing: "
                                   f"{reading.describe()}", values)
        return ConditionResult(True, values=values)
