"""The bias is measured through any keypoint rigid in the tool frame when the anchor is hidden.

The PCH's anchor (CentralScrew) faces away from the camera once the hook stands orthogonal to
the surface; vision still sees the hook. Each confirmed keypoint with a known tool-frame offset
gives the same bias, ``tracked - measured_cp ∘ offset``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from executive.devices.interfaces import Stamped
from executive.geometry import Pose
from executive.visual import (
    DEFAULT_KEYPOINT_OFFSETS,
    DEFAULT_TRACK_ONLY,
    VisualCorrection,
    consensus_residual,
)
from perception.scene import (
    TIP_ANCHOR,
    Instrument,
    InstrumentEstimate,
    KeypointTrack,
    Scene,
    TrackState,
)

BIAS = np.array([0.003, -0.002, 0.001])
POSE = Pose(np.array([0.01, 0.02, 0.09]), Rotation.from_euler("xyz", [20, -30, 50],
                                                             degrees=True).as_matrix())
PCH = DEFAULT_KEYPOINT_OFFSETS["pch"]


@dataclass
class StubDriver:
    """Kinematics that stand still at POSE (what VisualCorrection reads)."""

    stamp: float = 0.0

    def measured_cp_camera(self) -> Any:
        return Stamped(POSE, self.stamp)


def track(name: str, position: np.ndarray, state: TrackState = TrackState.CONFIRMED
          ) -> KeypointTrack:
    return KeypointTrack(name, position, np.zeros(3), np.eye(3) * 1e-8, state)


def scene(stamp: float, visible: dict[str, TrackState],
          misread: dict[str, np.ndarray] | None = None) -> Scene:
    """A Scene where the true tool is POSE shifted by BIAS; ``visible`` names the tracks;
    ``misread`` adds an error to some of them (lifted onto another part of the tool)."""
    errors = misread or {}
    tracks = {name: track(name, POSE.apply(np.array(PCH[name])) + BIAS
                          + errors.get(name, np.zeros(3)), state)
              for name, state in visible.items()}
    anchor = tracks.get(TIP_ANCHOR[Instrument.PCH])
    tip = None if anchor is None or anchor.state is TrackState.LOST else anchor.position
    tip_state = anchor.state if anchor is not None else TrackState.LOST
    estimate = InstrumentEstimate(Instrument.PCH, tracks, tip, tip_state)
    return Scene(stamp=stamp, completed=stamp, instruments={"pch": estimate})


def correction() -> tuple[VisualCorrection, StubDriver]:
    driver = StubDriver()
    c = VisualCorrection(driver, "pch", PCH["CentralScrew"],  # type: ignore[arg-type]
                         keypoint_offsets=PCH)
    return c, driver


def feed(c: VisualCorrection, driver: StubDriver, visible: dict[str, TrackState], n: int = 12
         ) -> None:
    for i in range(n):
        driver.stamp = 0.1 * i
        c.update(scene(0.1 * i, visible))


def test_with_the_anchor_hidden_the_hook_keypoints_measure_the_bias() -> None:
    c, driver = correction()
    feed(c, driver, {"CentralScrew": TrackState.LOST, "TipHook": TrackState.CONFIRMED,
                     "CentralHook": TrackState.CONFIRMED})
    state = c.state
    assert state.converged
    assert state.bias is not None
    assert np.allclose(state.bias, BIAS, atol=1e-9)
    assert c.last_residual is not None
    assert np.allclose(c.last_residual, BIAS, atol=1e-9)


def test_the_anchor_equivalent_tracked_position_is_where_the_anchor_truly_is() -> None:
    c, driver = correction()
    feed(c, driver, {"TipHook": TrackState.CONFIRMED}, n=2)
    tracked = c.tracked(scene(0.1, {"TipHook": TrackState.CONFIRMED}))
    assert tracked is not None
    assert np.allclose(tracked, POSE.apply(np.array(PCH["CentralScrew"])) + BIAS, atol=1e-9)


@pytest.mark.parametrize(("visible", "expected"), [
    ({"CentralScrew": TrackState.CONFIRMED}, TrackState.CONFIRMED),
    ({"CentralScrew": TrackState.LOST, "TipHook": TrackState.COASTING}, TrackState.COASTING),
    ({"CentralScrew": TrackState.LOST, "TipHook": TrackState.COASTING,
      "StartHook": TrackState.CONFIRMED}, TrackState.CONFIRMED),
    ({"CentralScrew": TrackState.LOST}, TrackState.LOST),
    ({}, TrackState.LOST),
])
def test_the_tool_counts_as_seen_through_its_best_tracked_keypoint(
        visible: dict[str, TrackState], expected: TrackState) -> None:
    c, _ = correction()
    assert c.track_state(scene(0.0, visible)) is expected


def test_coasting_keypoints_are_predictions_and_measure_nothing() -> None:
    c, driver = correction()
    feed(c, driver, {"TipHook": TrackState.COASTING})
    assert c.state.samples == 0
    assert c.last_residual is None


def test_without_offsets_only_the_anchor_counts_as_before() -> None:
    driver = StubDriver()
    c = VisualCorrection(driver, "pch", PCH["CentralScrew"])  # type: ignore[arg-type]
    feed(c, driver, {"TipHook": TrackState.CONFIRMED})
    assert c.state.samples == 0
    assert c.track_state(scene(0.0, {"TipHook": TrackState.CONFIRMED})) is TrackState.LOST


def test_the_default_offsets_are_the_twins_instrument_geometry() -> None:
    from sim.instruments import FBF_KEYPOINTS, PCH_KEYPOINTS

    for table, truth in ((DEFAULT_KEYPOINT_OFFSETS["pch"], PCH_KEYPOINTS),
                         (DEFAULT_KEYPOINT_OFFSETS["fbf"], FBF_KEYPOINTS)):
        assert set(table) == set(truth)
        for name, offset in table.items():
            assert np.allclose(offset, truth[name], atol=1e-12), name


#: A keypoint lifted onto another part of its tool reads millimetres nearer the camera.
ON_THE_SHAFT = np.array([0.0, 0.0, -0.0025])


def test_a_keypoint_lifted_onto_another_part_of_the_tool_is_outvoted() -> None:
    c, driver = correction()
    seen = {"CentralScrew": TrackState.CONFIRMED, "LeftScrewTop": TrackState.CONFIRMED,
            "RightScrewTop": TrackState.CONFIRMED, "TipHook": TrackState.CONFIRMED}
    for i in range(12):
        driver.stamp = 0.1 * i
        c.update(scene(0.1 * i, seen, misread={"TipHook": ON_THE_SHAFT}))
    assert c.state.bias is not None
    assert np.allclose(c.state.bias, BIAS, atol=1e-9)  # the other three agree
    assert c.last_residual is not None
    assert np.allclose(c.last_residual, BIAS, atol=1e-9)  # what the §8.11 monitor reads


def test_two_keypoints_that_disagree_measure_nothing() -> None:
    c, _ = correction()
    seen = {"CentralScrew": TrackState.CONFIRMED, "TipHook": TrackState.CONFIRMED}
    feed_once = scene(0.0, seen, misread={"TipHook": ON_THE_SHAFT})
    c.update(feed_once)
    assert c.state.samples == 0
    assert c.last_residual is None


def test_consensus_keeps_samples_near_the_median() -> None:
    good = [np.array([0.003, 0.0, 0.0]), np.array([0.0031, 0.0, 0.0001]),
            np.array([0.0029, 0.0001, 0.0])]
    bad = np.array([0.003, 0.0, -0.0025])
    result = consensus_residual([*good, bad], max_spread=0.001)
    assert result is not None
    assert np.allclose(result, np.mean(good, axis=0), atol=1e-12)
    single = consensus_residual([bad], max_spread=0.001)
    assert single is not None
    assert np.allclose(single, bad)
    assert consensus_residual([], max_spread=0.001) is None


def test_a_track_only_keypoint_shows_the_tool_but_measures_no_bias() -> None:
    """The twin's StartHook is measured on the clevis, 2.6 mm in front of its site."""
    driver = StubDriver()
    c = VisualCorrection(driver, "pch", PCH["CentralScrew"],  # type: ignore[arg-type]
                         keypoint_offsets=PCH, track_only=DEFAULT_TRACK_ONLY["pch"])
    seen = {"CentralScrew": TrackState.LOST, "StartHook": TrackState.CONFIRMED}
    for i in range(12):
        driver.stamp = 0.1 * i
        c.update(scene(0.1 * i, seen, misread={"StartHook": np.array([0.0, 0.0, -0.0026])}))
    assert c.track_state(scene(1.2, seen)) is TrackState.CONFIRMED
    assert c.state.samples == 0
    assert c.last_residual is None


SCREW_MISREAD = np.array([-0.0065, 0.005, -0.0006])  # builtin seed 71: a screw lifted 7 mm off


def converged() -> tuple[VisualCorrection, StubDriver]:
    c, driver = correction()
    feed(c, driver, {"CentralScrew": TrackState.CONFIRMED, "TipHook": TrackState.CONFIRMED}, n=30)
    assert c.state.converged
    return c, driver


def test_a_keypoint_outvoted_beside_others_is_not_believed_alone_afterwards() -> None:
    c, driver = converged()
    both = {"LeftScrewTop": TrackState.CONFIRMED, "TipHook": TrackState.CONFIRMED}
    driver.stamp = 3.0
    c.update(scene(3.0, both, misread={"LeftScrewTop": SCREW_MISREAD}))
    assert c.last_residual is not None
    assert np.allclose(c.last_residual, BIAS, atol=1e-9), "the one near the converged bias"
    assert c.suspect == {"LeftScrewTop"}
    alone = {"LeftScrewTop": TrackState.CONFIRMED, "TipHook": TrackState.COASTING}
    driver.stamp = 3.1
    c.update(scene(3.1, alone, misread={"LeftScrewTop": SCREW_MISREAD}))
    assert c.last_residual_stamp == 3.0, "no measurement from the suspect screw alone"
    assert c.tracked(scene(3.1, alone, misread={"LeftScrewTop": SCREW_MISREAD})) is None
    assert c.state.bias is not None
    assert np.allclose(c.state.bias, BIAS, atol=1e-6)


def test_a_suspect_keypoint_is_trusted_again_once_it_agrees_or_its_track_is_new() -> None:
    c, driver = converged()
    both = {"LeftScrewTop": TrackState.CONFIRMED, "TipHook": TrackState.CONFIRMED}

    def update(stamp: float, visible: dict[str, TrackState], misread: bool) -> None:
        driver.stamp = stamp
        c.update(scene(stamp, visible, misread={"LeftScrewTop": SCREW_MISREAD} if misread else {}))

    update(3.0, both, misread=True)
    assert c.suspect == {"LeftScrewTop"}
    update(3.1, both, misread=False)  # read right again, beside the TipHook
    assert c.suspect == set()
    update(3.2, both, misread=True)
    assert c.suspect == {"LeftScrewTop"}
    update(3.3, {"LeftScrewTop": TrackState.LOST, "TipHook": TrackState.CONFIRMED}, misread=True)
    assert c.suspect == set(), "a lost track starts again as a new measurement"


#: builtin seed 109: a TipHook lifted 7 mm off, onto the tissue behind the hook's thin tip.
TIP_ON_TISSUE = np.array([0.001, -0.002, 0.0068])


def test_suspects_read_where_the_converged_bias_puts_them_are_trusted_again() -> None:
    """Builtin seed 109: screws outvoted for a moment stay suspect while read right, and a
    lone misread TipHook must not be the only sample then."""
    c, driver = converged()
    screws = ("LeftScrewTop", "RightScrewTop")
    driver.stamp = 3.0
    outvoted = {name: TrackState.CONFIRMED for name in (*screws, "TipHook", "StartHook",
                                                        "CentralHook")}
    c.update(scene(3.0, outvoted, misread={"LeftScrewTop": SCREW_MISREAD,
                                           "RightScrewTop": -SCREW_MISREAD}))
    assert c.suspect == set(screws)
    driver.stamp = 3.1
    turned = {name: TrackState.CONFIRMED for name in (*screws, "TipHook")}
    c.update(scene(3.1, turned, misread={"TipHook": TIP_ON_TISSUE}))
    assert c.last_residual_stamp == 3.1
    assert c.last_residual is not None
    assert np.allclose(c.last_residual, BIAS, atol=1e-9), "the screws, read right, measure"
    assert c.suspect == {"TipHook"}


def test_a_true_shift_of_the_kinematics_still_reaches_the_monitor() -> None:
    """Every keypoint moves alike: they agree, nothing is suspect, the residual shows it."""
    c, driver = converged()
    driver.stamp = 3.0
    shift = np.array([0.009, 0.0, 0.0])
    seen = {"CentralScrew": TrackState.CONFIRMED, "LeftScrewTop": TrackState.CONFIRMED,
            "TipHook": TrackState.CONFIRMED}
    c.update(scene(3.0, seen, misread=dict.fromkeys(seen, shift)))
    assert c.last_residual is not None
    assert np.allclose(c.last_residual, BIAS + shift, atol=1e-9)
    assert c.suspect == set()


def test_a_true_shift_is_measured_even_with_suspects_left_from_before() -> None:
    """Suspects are re-admitted only where the *old* bias puts them: after a true shift
    every keypoint reads off it alike, none is re-admitted, and the shift is measured."""
    c, driver = converged()
    driver.stamp = 3.0
    outvoted = {name: TrackState.CONFIRMED for name in ("LeftScrewTop", "TipHook", "StartHook")}
    c.update(scene(3.0, outvoted, misread={"LeftScrewTop": SCREW_MISREAD}))
    assert c.suspect == {"LeftScrewTop"}
    shift = np.array([0.009, 0.0, 0.0])
    driver.stamp = 3.1
    c.update(scene(3.1, outvoted, misread=dict.fromkeys(outvoted, shift)))
    assert c.last_residual is not None
    assert np.allclose(c.last_residual, BIAS + shift, atol=1e-9)


#: builtin seed 30: a RightScrewTop lifted behind the tool (the window on the learned mask's edge
#: mixed the screw with the tissue behind it); the StartHook read on the clevis, as always.
SCREW_BEHIND = np.array([0.0014, -0.0015, 0.0075])
ON_THE_CLEVIS = np.array([0.0, 0.0, -0.0028])


def witnessed() -> tuple[VisualCorrection, StubDriver]:
    driver = StubDriver()
    c = VisualCorrection(driver, "pch", PCH["CentralScrew"],  # type: ignore[arg-type]
                         keypoint_offsets=PCH, track_only=DEFAULT_TRACK_ONLY["pch"])
    for i in range(30):
        driver.stamp = 0.1 * i
        c.update(scene(0.1 * i, {"CentralScrew": TrackState.CONFIRMED,
                                 "TipHook": TrackState.CONFIRMED}))
    assert c.state.converged
    return c, driver


def test_a_lone_keypoint_far_from_a_track_only_witness_measures_nothing() -> None:
    c, driver = witnessed()
    seen = {"StartHook": TrackState.CONFIRMED, "RightScrewTop": TrackState.CONFIRMED}
    misread = {"StartHook": ON_THE_CLEVIS, "RightScrewTop": SCREW_BEHIND}
    for stamp in (3.0, 3.1, 3.2):
        driver.stamp = stamp
        c.update(scene(stamp, seen, misread=misread))
    assert c.last_residual_stamp == pytest.approx(2.9), "nothing measured since the screw"
    assert c.suspect == {"RightScrewTop"}
    assert c.state.bias is not None
    assert np.allclose(c.state.bias, BIAS, atol=1e-6)


def test_a_lone_keypoint_within_the_witness_gate_measures_the_bias() -> None:
    c, driver = witnessed()
    seen = {"StartHook": TrackState.CONFIRMED, "RightScrewTop": TrackState.CONFIRMED}
    driver.stamp = 3.0
    c.update(scene(3.0, seen, misread={"StartHook": ON_THE_CLEVIS}))
    assert c.last_residual_stamp == 3.0
    assert c.last_residual is not None
    assert np.allclose(c.last_residual, BIAS, atol=1e-9)
    assert c.suspect == set()


def test_a_true_shift_moves_the_witness_too_and_reaches_the_monitor() -> None:
    c, driver = witnessed()
    shift = np.array([0.009, 0.0, 0.0])
    seen = {"StartHook": TrackState.CONFIRMED, "RightScrewTop": TrackState.CONFIRMED}
    driver.stamp = 3.0
    c.update(scene(3.0, seen, misread={"StartHook": ON_THE_CLEVIS + shift,
                                       "RightScrewTop": shift}))
    assert c.last_residual is not None
    assert np.allclose(c.last_residual, BIAS + shift, atol=1e-9)
    assert c.suspect == set()


# A new track alone, off the converged bias, is on probation (builtin seeds 108, 109, 112:
# each faulted when a track restarted on a misread keypoint was confirmed the moment the good
# keypoint was lost, and was believed as the only sample).

def restart(c: VisualCorrection, driver: StubDriver, stamp: float, visible: dict[str, TrackState],
            misread: dict[str, np.ndarray] | None = None) -> None:
    """``visible``'s tracks start (tentative, one Scene) and are confirmed the next."""
    starting = {name: TrackState.TENTATIVE if state is TrackState.CONFIRMED else state
                for name, state in visible.items()}
    for t, states in ((stamp, starting), (stamp + 0.1, visible)):
        driver.stamp = t
        c.update(scene(t, states, misread=misread))


def test_a_new_track_alone_off_the_converged_bias_measures_nothing() -> None:
    """Builtin seed 112: the TipHook lost, a LeftScrewTop restarted 7 mm off is all that is seen."""
    c, driver = converged()
    alone = {"LeftScrewTop": TrackState.CONFIRMED, "TipHook": TrackState.LOST,
             "CentralScrew": TrackState.LOST}
    restart(c, driver, 3.0, alone, misread={"LeftScrewTop": SCREW_MISREAD})
    assert c.last_residual_stamp == pytest.approx(2.9), "nothing measured from the new screw"
    assert c.probation >= {"LeftScrewTop"}
    assert c.state.bias is not None
    assert np.allclose(c.state.bias, BIAS, atol=1e-6)


def test_a_new_anchor_alone_off_the_converged_bias_measures_nothing() -> None:
    """Builtin seed 108: the FBF's Center (its anchor) restarted 34 mm off, confirmed alone."""
    c, driver = converged()
    off = np.array([0.02, -0.025, 0.01])
    driver.stamp = 3.0
    c.update(scene(3.0, {"CentralScrew": TrackState.LOST, "TipHook": TrackState.LOST}))
    restart(c, driver, 3.1, {"CentralScrew": TrackState.CONFIRMED},
            misread={"CentralScrew": off})
    assert c.last_residual_stamp == pytest.approx(2.9)
    assert "CentralScrew" in c.probation


def test_a_new_track_alone_where_the_bias_puts_it_measures() -> None:
    c, driver = converged()
    restart(c, driver, 3.0, {"LeftScrewTop": TrackState.CONFIRMED, "TipHook": TrackState.LOST,
                             "CentralScrew": TrackState.LOST})
    assert c.last_residual_stamp == pytest.approx(3.1)
    assert c.last_residual is not None
    assert np.allclose(c.last_residual, BIAS, atol=1e-9)
    assert "LeftScrewTop" not in c.probation


def test_a_new_track_measures_alone_once_another_keypoint_agreed_with_it() -> None:
    c, driver = converged()
    seen = {"LeftScrewTop": TrackState.CONFIRMED, "TipHook": TrackState.CONFIRMED}
    restart(c, driver, 3.0, {"LeftScrewTop": TrackState.CONFIRMED, "TipHook": TrackState.CONFIRMED})
    assert "LeftScrewTop" not in c.probation, "it agreed with the TipHook"
    shift = np.array([0.004, 0.0, 0.0])  # then read off the old bias, alone: a slow drift, say
    driver.stamp = 3.2
    c.update(scene(3.2, {**seen, "TipHook": TrackState.COASTING},
                   misread={"LeftScrewTop": shift}))
    assert c.last_residual_stamp == pytest.approx(3.2)
    assert c.last_residual is not None
    assert np.allclose(c.last_residual, BIAS + shift, atol=1e-9)


def test_a_true_shift_seen_by_new_tracks_together_reaches_the_monitor() -> None:
    """The tool jumps in the image: every track restarts, and they agree off the old bias."""
    c, driver = converged()
    shift = np.array([0.009, 0.0, 0.0])
    seen = {"CentralScrew": TrackState.CONFIRMED, "LeftScrewTop": TrackState.CONFIRMED,
            "TipHook": TrackState.CONFIRMED}
    restart(c, driver, 3.0, seen, misread=dict.fromkeys(seen, shift))
    assert c.last_residual_stamp == pytest.approx(3.1)
    assert c.last_residual is not None
    assert np.allclose(c.last_residual, BIAS + shift, atol=1e-9)
    assert c.probation & set(seen) == set()


def test_the_price_a_true_shift_seen_by_one_new_track_alone_is_not_measured() -> None:
    """The trade-off, stated: with one new keypoint and nothing to corroborate it, a true shift
    cannot be told from a misread and is left unmeasured (docs/skills.md)."""
    c, driver = converged()
    shift = np.array([0.009, 0.0, 0.0])
    restart(c, driver, 3.0, {"LeftScrewTop": TrackState.CONFIRMED, "TipHook": TrackState.LOST,
                             "CentralScrew": TrackState.LOST},
            misread={"LeftScrewTop": shift})
    assert c.last_residual_stamp == pytest.approx(2.9)


def test_a_track_confirmed_again_after_it_coasted_is_on_probation() -> None:
    """Builtin seed 109 (tenth session): the FBF's Center coasted, its prediction drifting, and
    was confirmed again on a misread 6.9 mm off, the only keypoint measuring the tool."""
    c, driver = converged()
    off = np.array([0.005, 0.0, -0.003])
    for stamp, state in ((3.0, TrackState.COASTING), (3.1, TrackState.CONFIRMED)):
        driver.stamp = stamp
        c.update(scene(stamp, {"CentralScrew": state}, misread={"CentralScrew": off}))
    assert c.last_residual_stamp == pytest.approx(2.9), "the misread alone measures nothing"
    driver.stamp = 3.2
    c.update(scene(3.2, {"CentralScrew": TrackState.CONFIRMED}))  # read right again
    assert c.last_residual_stamp == pytest.approx(3.2)
    assert "CentralScrew" not in c.probation


def test_reading_the_tracked_anchor_does_not_measure_the_scene_again(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The metrics read `tracked` after every tick: it reads what `update` measured of that
    Scene, so reading cannot move the suspect and probation sets the control loop relies on."""
    c, driver = converged()
    hidden = {"LeftScrewTop": TrackState.CONFIRMED, "TipHook": TrackState.CONFIRMED}
    driver.stamp = 3.0
    s = scene(3.0, hidden)
    c.update(s)
    assert c.last_residual is not None
    measured = c.last_residual.copy()

    def measure_again(scene: Scene) -> None:
        raise AssertionError("the Scene was measured again")

    monkeypatch.setattr(c, "_residual", measure_again)
    tracked = c.tracked(s)
    assert tracked is not None
    anchor = POSE.apply(np.array(PCH["CentralScrew"]))
    assert np.allclose(tracked, anchor + measured, atol=1e-9)


# A bias rigid in the tool frame (the twin's: the tool truly is at measured_cp ∘ bias) turns
# with the tool; `bias_frame: tool` estimates it there.

TOOL_BIAS = np.array([0.0, -0.003, 0.0])  # builtin seed 109's hook: 3 mm, mostly across it
TURNED = Pose(POSE.position, Rotation.from_euler("xyz", [20, -30, 230], degrees=True).as_matrix())


@dataclass
class TurningDriver:
    """Kinematics that stand at ``pose`` (set by the test)."""

    pose: Pose = POSE
    stamp: float = 0.0

    def measured_cp_camera(self) -> Any:
        return Stamped(self.pose, self.stamp)


def tool_scene(stamp: float, pose: Pose, visible: dict[str, TrackState]) -> Scene:
    """Each keypoint where a tool at ``pose ∘ TOOL_BIAS`` (translation only) truly puts it."""
    truly = Pose(pose.apply(TOOL_BIAS), pose.rotation)
    tracks = {name: track(name, truly.apply(np.array(PCH[name])), state)
              for name, state in visible.items()}
    anchor = tracks.get(TIP_ANCHOR[Instrument.PCH])
    tip = None if anchor is None or anchor.state is TrackState.LOST else anchor.position
    estimate = InstrumentEstimate(Instrument.PCH, tracks, tip,
                                  anchor.state if anchor is not None else TrackState.LOST)
    return Scene(stamp=stamp, completed=stamp, instruments={"pch": estimate})


def converged_at_pose(bias_frame: str) -> tuple[VisualCorrection, TurningDriver]:
    driver = TurningDriver()
    c = VisualCorrection(driver, "pch", PCH["CentralScrew"],  # type: ignore[arg-type]
                         keypoint_offsets=PCH, bias_frame=bias_frame)  # type: ignore[arg-type]
    seen = {"CentralScrew": TrackState.CONFIRMED, "TipHook": TrackState.CONFIRMED}
    for i in range(30):
        driver.stamp = 0.1 * i
        c.update(tool_scene(0.1 * i, POSE, seen))
    assert c.state.converged
    return c, driver


def test_a_tool_frame_bias_follows_the_tool_as_it_turns() -> None:
    """Builtin seed 109: `align` turned the hook and no keypoint measured it for 16 s; a
    camera-frame bias left the believed tip where the bias had been before the turn."""
    true_tip = TURNED.apply(TOOL_BIAS)
    errors = {}
    for frame in ("tool", "camera"):
        c, driver = converged_at_pose(frame)
        driver.pose, driver.stamp = TURNED, 5.0
        c.record_kinematics()
        errors[frame] = float(np.linalg.norm(c.true_tip().position - true_tip))
    assert errors["tool"] < 1e-9
    assert errors["camera"] > 0.002, "the camera-frame bias stayed behind (3 mm turned 210°)"


def test_a_tool_frame_bias_commands_the_goal_as_the_tool_will_stand_there() -> None:
    c, _ = converged_at_pose("tool")
    target = Pose(np.array([0.0, 0.01, 0.1]), TURNED.rotation)
    goal = c.command_for(target)
    assert np.allclose(Pose(goal.apply(TOOL_BIAS), goal.rotation).position, target.position,
                       atol=1e-9)


def test_with_a_tool_frame_bias_the_monitor_still_reads_the_camera_frame_residual() -> None:
    c, driver = converged_at_pose("tool")
    driver.pose, driver.stamp = TURNED, 5.0
    c.update(tool_scene(5.0, TURNED, {"CentralScrew": TrackState.CONFIRMED,
                                      "TipHook": TrackState.CONFIRMED}))
    assert c.last_residual_stamp == 5.0
    assert c.last_residual is not None
    assert np.allclose(c.last_residual, TURNED.rotation @ TOOL_BIAS, atol=1e-9)


def test_an_unknown_bias_frame_is_refused() -> None:
    with pytest.raises(ValueError, match="bias_frame"):
        VisualCorrection(TurningDriver(), "pch", bias_frame="base")  # type: ignore[arg-type]
