"""Turn an :class:`~sim.anatomy.Anatomy` into a compiled MuJoCo model.

The MJCF is written as text (flexcomp is an MJCF macro) and then completed through
``MjSpec`` for what XML cannot carry inline: the seeded liver texture.

Physics that matter are real MuJoCo physics:

* the gallbladder is a 2D ``flexcomp`` shell (one body with three slide joints per vertex,
  Saint Venant–Kirchhoff membrane integrated implicitly by the ``discrete`` integrator;
  shell bending is left out because it cost more than all the rest of a step), colliding
  with the liver;
* each boundary vertex is tied to the liver bed by a slack, tension-only connective link (a
  spatial tendon with a length limit: a rope), released at run time by clearing its
  ``tendon_limited`` when it is cut; the neck's firm attachments (the cystic pedicle) are
  stiff ``connect`` equalities, released through ``eq_active``;
* every vertex has an inactive ``connect`` equality to the FBF body: grasping activates the
  nearest few with the anchor set to where the vertex is inside the jaws at that instant.

The liver collides as an exact sphere (its visual mesh is a patch of the same sphere), which is
both the cheapest collision in MuJoCo and exact for the gently curved surface.
"""

from __future__ import annotations

import mujoco
import numpy as np

from sim.anatomy import Anatomy
from sim.config import SimConfig
from sim.instruments import fbf_xml, pch_xml

HIDDEN_GROUP = 4  # geom group not drawn; liver-bed patches live here until exposed
VISIBLE_GROUP = 2
COLLISION_GROUP = 3


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.7g}" for v in np.asarray(values).ravel())


def _mj_camera_axes(rotation: np.ndarray) -> str:
    """MJCF ``xyaxes`` of a camera whose OpenCV optical rotation is ``rotation``.

    MuJoCo cameras look along their -z with y up; OpenCV looks along +z with y down. So the
    MuJoCo x axis is the optical x, and the MuJoCo y axis is minus the optical y.
    """
    return _fmt(np.concatenate([rotation[:, 0], -rotation[:, 1]]))


#: Liver-bed patches float this far above the liver surface, so they render over it.
BED_LIFT = 0.00005


#: Half-thickness of a liver-bed patch.
BED_HALF_THICKNESS = 0.00005


def _bed_patches(anatomy: Anatomy, radius: float, shape: str) -> str:
    """One thin patch per attachment on the liver, hidden until its attachment is cut.

    ``strand`` (``cut.liver_bed``): a disc of ``radius`` under the vertex's rest position, which
    the world moves to the strand's midpoint when it is cut. ``fossa``: a flat ellipsoid, the
    same disc at rest, which the world stretches over the liver the vertex has left
    (``SimWorld.expose_bed``).
    """
    geom = ('type="cylinder" size="{r} {t}"' if shape == "strand"
            else 'type="ellipsoid" size="{r} {r} {t}"')
    size = geom.format(r=f"{radius:.6g}", t=f"{BED_HALF_THICKNESS:.6g}")
    out = []
    for k, vid in enumerate(anatomy.boundary):
        on_surface, normal = anatomy.on_liver(anatomy.points[vid], BED_LIFT)
        out.append(
            f'<geom name="bed_{k}" {size} '
            f'pos="{_fmt(on_surface)}" zaxis="{_fmt(normal)}" material="liver_bed" '
            f'group="{HIDDEN_GROUP}" contype="0" conaffinity="0"/>'
        )
    return "\n".join(out)


def build_xml(anatomy: Anatomy, config: SimConfig) -> str:
    tissue, phys, cam = config.tissue, config.physics, config.camera
    colours = anatomy.colours
    spacing = anatomy.length / (anatomy.nu - 1)
    # Firm (neck) attachments: the cystic pedicle holds the vertex where it is (a stiff
    # connect). The others are tension-only links, added as tendons in build_model.
    attachments = [
        f'<connect name="att_{k}" body1="gb_{vid}" anchor="0 0 0" solref="0.01 1"/>'
        for k, vid in enumerate(anatomy.boundary)
        if anatomy.firm[k]
    ]
    grasps = [
        f'<connect name="grasp_{i}" body1="gb_{i}" body2="fbf" anchor="0 0 0" active="false" '
        f'solref="0.01 1"/>'
        for i in range(anatomy.points.shape[0])
    ]
    fovy_deg = np.degrees(cam.fovy)
    right_pos = anatomy.camera_position + anatomy.camera_rotation[:, 0] * cam.baseline
    gb_rgba = _fmt(np.array(colours["gallbladder"]))
    extent = float(np.ptp(anatomy.liver_vertices, axis=0).max())
    return f"""
<mujoco model="surgex-twin-{anatomy.seed}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{phys.timestep}" integrator="discrete" solver="Newton"
          iterations="{phys.iterations}" tolerance="1e-6" gravity="0 0 {-phys.gravity}"/>
  <size memory="32M"/>
  <statistic extent="{extent:.5g}" center="0 0 0"/>
  <visual>
    <global offwidth="{cam.width}" offheight="{cam.height}" fovy="{fovy_deg:.6g}"/>
    <quality shadowsize="0" offsamples="0"/>
    <map znear="{cam.znear / extent:.6g}" zfar="{cam.zfar / extent:.6g}"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.15 0.15 0.15" specular="0.05 0.05 0.05"/>
    <rgba haze="0 0 0 1"/>
  </visual>
  <asset>
    <material name="liver" texture="liver_tex" texrepeat="1 1" specular="0.35"
              shininess="0.4" rgba="{_fmt(np.array(colours["liver"]))}"/>
    <material name="liver_bed" rgba="{_fmt(np.array(colours["liver_bed"]))}" specular="0.1"
              shininess="0.1"/>
    <material name="gallbladder" rgba="{gb_rgba}" specular="0.5" shininess="0.6"/>
    <material name="metal" rgba="0.62 0.63 0.65 1" specular="0.9" shininess="0.9"
              reflectance="0"/>
    <material name="black" rgba="0.05 0.05 0.05 1" specular="0.35" shininess="0.5"/>
    <mesh name="liver_mesh" vertex="{_fmt(anatomy.liver_vertices)}"
          face="{_fmt(anatomy.liver_faces)}" texcoord="{_fmt(anatomy.liver_texcoord)}"
          inertia="shell"/>
  </asset>
  <worldbody>
    <light name="endoscope_light" pos="{_fmt(anatomy.light_position)}"
           dir="{_fmt(anatomy.light_direction)}" directional="false" castshadow="false"
           diffuse="{anatomy.light_diffuse:.4g} {anatomy.light_diffuse:.4g}
           {anatomy.light_diffuse:.4g}" specular="0.3 0.3 0.3" attenuation="1 0 0"
           cutoff="80" exponent="2"/>
    <geom name="liver" type="mesh" mesh="liver_mesh" material="liver" contype="0"
          conaffinity="0" group="{VISIBLE_GROUP}"/>
    <geom name="liver_collision" type="sphere" size="{anatomy.liver_radius:.7g}"
          pos="0 0 {-anatomy.liver_radius:.7g}" group="{COLLISION_GROUP}" rgba="0 0 0 0"
          friction="{tissue.friction}" contype="1" conaffinity="1"/>
    {_bed_patches(anatomy, 0.65 * spacing, config.cut.liver_bed)}
    <camera name="ecm_left" pos="{_fmt(anatomy.camera_position)}"
            xyaxes="{_mj_camera_axes(anatomy.camera_rotation)}" fovy="{fovy_deg:.6g}"/>
    <camera name="ecm_right" pos="{_fmt(right_pos)}"
            xyaxes="{_mj_camera_axes(anatomy.camera_rotation)}" fovy="{fovy_deg:.6g}"/>
    {fbf_xml()}
    {pch_xml()}
    <flexcomp name="gb" type="direct" dim="2" radius="{tissue.vertex_radius:.6g}"
              mass="{tissue.gallbladder_mass:.6g}" point="{_fmt(anatomy.points)}"
              element="{_fmt(anatomy.triangles)}" material="gallbladder">
      <contact selfcollide="none" contype="1" conaffinity="1" condim="3"
               friction="{tissue.friction}" solref="0.008 1"/>
      <edge equality="false"/>
      <elasticity young="{tissue.young:.6g}" poisson="{tissue.poisson:.6g}"
                  thickness="{tissue.thickness:.6g}" damping="{tissue.damping:.6g}"
                  elastic2d="stretch"/>
    </flexcomp>
  </worldbody>
  <equality>
    {"".join(attachments)}
    {"".join(grasps)}
  </equality>
</mujoco>
"""


def _add_links(spec: mujoco.MjSpec, anatomy: Anatomy, config: SimConfig) -> None:
    """One tension-only connective link per non-firm attachment: a spatial tendon from a site
    on the edge vertex to a site on the liver, limited to ``[0, rest length]`` (a rope: no
    force while slack, a stiff one-sided constraint once taut). Flexcomp vertex bodies exist
    only once the XML is parsed, hence MjSpec."""
    tissue = config.tissue
    for k, vid in enumerate(anatomy.boundary):
        if anatomy.firm[k]:
            continue
        spec.body(f"gb_{vid}").add_site(name=f"att_{k}_gb", group=HIDDEN_GROUP)
        spec.worldbody.add_site(
            name=f"att_{k}_liver", pos=anatomy.anchors[k].tolist(), group=HIDDEN_GROUP
        )
        tendon = spec.add_tendon(
            name=f"att_{k}",
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            range=[0.0, float(anatomy.link_length[k])],
            group=HIDDEN_GROUP,
            rgba=[0.0, 0.0, 0.0, 0.0],
            width=0.0002,
        )
        tendon.solref_limit = [tissue.attachment_timeconst, tissue.attachment_damping_ratio]
        tendon.wrap_site(f"att_{k}_gb")
        tendon.wrap_site(f"att_{k}_liver")


def build_model(anatomy: Anatomy, config: SimConfig) -> mujoco.MjModel:
    """Compile the model for ``anatomy``; the liver texture and the connective links are added
    through MjSpec."""
    spec = mujoco.MjSpec.from_string(build_xml(anatomy, config))
    _add_links(spec, anatomy, config)
    tex = anatomy.liver_texture
    texture = spec.add_texture(
        name="liver_tex",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        width=int(tex.shape[1]),
        height=int(tex.shape[0]),
        nchannel=3,
    )
    texture.data = np.ascontiguousarray(tex).tobytes()
    return spec.compile()
