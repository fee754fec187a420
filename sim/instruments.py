"""Instrument geometry: FBF and PCH, their tool frames and dataset keypoints.

Tool frames (what ``measured_cp`` reports, as the dVRK's tool-tip frame): z points distally
along the jaws / hook, the jaws open in the tool's y–z plane (rotation about x), and the
hook bends toward +y.

* FBF: origin at ``Center``, midway along the closed jaws (the grasp point).
* PCH: origin at ``CentralHook``, the bend of the hook: the electrode point that touches
  tissue, used by the cut and collateral models ("the hook tip").

Keypoints follow the authors' dataset (:data:`perception.scene.KEYPOINTS`); their positions in
the tool frame are :data:`FBF_KEYPOINTS` / :data:`PCH_KEYPOINTS` (the FBF tips move with the
jaw). Note that the tracked tip anchor of the PCH (``CentralScrew``) sits about 6.5 mm behind
the electrode, as on the real instrument.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import numpy as np

from perception.scene import KEYPOINTS, Instrument

MM = 1e-3

#: FBF jaw geometry
FBF_JAW_LENGTH = 9.0 * MM
FBF_PIVOT_Z = -4.5 * MM
FBF_WRIST = (-12.0 * MM, -5.0 * MM)  # z range of the wrist/clevis
PCH_CLEVIS = (-9.5 * MM, -3.5 * MM)
WRIST_RADIUS = 2.6 * MM
SHAFT_RADIUS = 4.2 * MM
SHAFT_HALF_LENGTH = 0.08

#: Keypoints fixed in the tool frame (FBF tips are on the jaws, see :func:`fbf_tip`).
FBF_KEYPOINTS: Mapping[str, tuple[float, float, float]] = MappingProxyType(
    {
        "Head": (0.0, 0.0, FBF_WRIST[0]),
        "Edge": (0.0, WRIST_RADIUS, FBF_WRIST[1] - 1.0 * MM),
        "Center": (0.0, 0.0, 0.0),
    }
)
PCH_KEYPOINTS: Mapping[str, tuple[float, float, float]] = MappingProxyType(
    {
        "LeftScrewBottom": (-1.6 * MM, -WRIST_RADIUS, -8.5 * MM),
        "LeftScrewTop": (-1.6 * MM, -WRIST_RADIUS, -4.5 * MM),
        "CentralScrew": (0.0, -WRIST_RADIUS, -6.0 * MM),
        "StartHook": (0.0, 0.0, -3.5 * MM),
        "CentralHook": (0.0, 0.0, 0.0),
        "TipHook": (0.0, 2.0 * MM, 0.8 * MM),
        "RightScrewTop": (1.6 * MM, -WRIST_RADIUS, -4.5 * MM),
        "RightScrewBottom": (1.6 * MM, -WRIST_RADIUS, -8.5 * MM),
    }
)
assert set(PCH_KEYPOINTS) == set(KEYPOINTS[Instrument.PCH])

#: The PCH's electrode point in its tool frame (the tool-frame origin).
PCH_ELECTRODE = (0.0, 0.0, 0.0)


def _site(name: str, pos: tuple[float, float, float]) -> str:
    return f'<site name="{name}" pos="{pos[0]:.6g} {pos[1]:.6g} {pos[2]:.6g}" size="0.0003"/>'


def fbf_xml() -> str:
    """Bodies of the FBF: the mocap tool body with its two jaws, and the shaft."""
    wz0, wz1 = FBF_WRIST
    jl = FBF_JAW_LENGTH
    sites = "".join(_site(f"fbf/{k}", v) for k, v in FBF_KEYPOINTS.items())
    return f"""
    <body name="fbf" mocap="true">
      <geom name="fbf/wrist" type="capsule" fromto="0 0 {wz0} 0 0 {wz1}"
            size="{WRIST_RADIUS}" material="metal"/>
      <geom name="fbf/pin" type="cylinder" fromto="-{WRIST_RADIUS} 0 {FBF_PIVOT_Z}
            {WRIST_RADIUS} 0 {FBF_PIVOT_Z}" size="{1.0 * MM}" material="black"/>
      {sites}
      <body name="fbf/jaw_left" pos="0 0 {FBF_PIVOT_Z}">
        <geom name="fbf/jaw_left" type="box" pos="0 -{0.45 * MM} {jl / 2}"
              size="{1.3 * MM} {0.45 * MM} {jl / 2}" material="metal"/>
        {_site("fbf/TipLeft", (0.0, -0.45 * MM, jl))}
      </body>
      <body name="fbf/jaw_right" pos="0 0 {FBF_PIVOT_Z}">
        <geom name="fbf/jaw_right" type="box" pos="0 {0.45 * MM} {jl / 2}"
              size="{1.3 * MM} {0.45 * MM} {jl / 2}" material="metal"/>
        {_site("fbf/TipRight", (0.0, 0.45 * MM, jl))}
      </body>
    </body>
    <body name="fbf/shaft" mocap="true">
      <geom name="fbf/shaft" type="cylinder" size="{SHAFT_RADIUS} {SHAFT_HALF_LENGTH}"
            material="black"/>
    </body>"""


def pch_xml() -> str:
    """Bodies of the PCH: the mocap tool body (insulated clevis, metal hook) and the shaft."""
    cz0, cz1 = PCH_CLEVIS
    tip = PCH_KEYPOINTS["TipHook"]
    sites = "".join(_site(f"pch/{k}", v) for k, v in PCH_KEYPOINTS.items())
    screws = "".join(
        f'<geom name="pch/screw_{i}" type="cylinder" pos="{p[0]} {p[1] + 0.2 * MM} {p[2]}" '
        f'zaxis="0 1 0" size="{0.55 * MM} {0.25 * MM}" material="metal"/>'
        for i, (k, p) in enumerate(PCH_KEYPOINTS.items())
        if "Screw" in k
    )
    return f"""
    <body name="pch" mocap="true">
      <geom name="pch/clevis" type="capsule" fromto="0 0 {cz0} 0 0 {cz1}"
            size="{WRIST_RADIUS}" material="black"/>
      {screws}
      <geom name="pch/rod" type="capsule" fromto="0 0 {cz1} 0 0 0" size="{0.5 * MM}"
            material="metal"/>
      <geom name="pch/hook" type="capsule" fromto="0 0 0 {tip[0]} {tip[1]} {tip[2]}"
            size="{0.45 * MM}" material="metal"/>
      {sites}
    </body>
    <body name="pch/shaft" mocap="true">
      <geom name="pch/shaft" type="cylinder" size="{SHAFT_RADIUS} {SHAFT_HALF_LENGTH}"
            material="black"/>
    </body>"""


def shaft_back(tool: str) -> np.ndarray:
    """Proximal end of the wrist in the tool frame, where the shaft begins."""
    z = FBF_WRIST[0] if tool == "fbf" else PCH_CLEVIS[0]
    return np.array([0.0, 0.0, z])
