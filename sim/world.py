"""The twin's world: MuJoCo model and data, the arms, the ESU and the tissue models.

One :class:`SimWorld` owns the physics. Time only moves through :meth:`SimWorld.step_until`
(called by :class:`sim.clock.SimClock`), in control periods: each period updates the arms
(mocap poses), the jaw and grasp, the ESU watchdog, and the cut/collateral models, then steps
MuJoCo. Everything is seeded, so one seed gives one trajectory. A re-entrant lock guards the
physics so a perception thread may capture while the tick loop steps.

Tissue models (all driven by MuJoCo state, the physics itself is MuJoCo's):

* grasp: when the FBF jaws close through the hold angle with flex vertices inside the jaw
  volume, the flex triangle under the jaws' centre and the nearest others are connected to the
  jaw body (``connect`` equalities switched on with the anchor where each vertex is). Nothing
  inside → nothing grasped; the jaw then closes to 0 and shows no tissue effort.
* tear: when the grasp equalities' constraint force exceeds ``tear_force`` for ``tear_time``
  the grasp slips (equalities off).
* cut: an attachment (its strand, vertex to liver anchor: :meth:`World.attachment_nearest`)
  within ``r_cut`` of the energised PCH electrode for ``t_dwell`` of
  continuous dwell is released (its link's limit or the pedicle's equality off) and its
  liver-bed patch is shown.
* collateral: energy delivered with the electrode on the liver and farther than
  ``collateral_exclusion`` from every attachment burns liver: the burnt area is rasterised on a
  grid of ``burn_cell`` and the delivered energy summed.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import mujoco
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from executive.devices.interfaces import EnergyMode
from executive.geometry import Pose
from sim.anatomy import Anatomy, generate
from sim.config import GraspConfig, SimConfig
from sim.esu import SimEnergyUnit
from sim.model import BED_LIFT, VISIBLE_GROUP, build_model
from sim.psm import SimPSM

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class CutEvent:
    time: float
    attachment: int
    position: FloatArray  # world


@dataclass(frozen=True)
class GraspEvent:
    time: float
    kind: str  # "grasp", "release", "tear", "miss"
    vertices: tuple[int, ...] = ()
    tension: float = 0.0


@dataclass
class CollateralDamage:
    """Burns of the liver away from the attachments."""

    cells: set[tuple[int, int]] = field(default_factory=set)
    energy: float = 0.0  # J
    cell_area: float = 0.0  # m²

    @property
    def area(self) -> float:
        """Burnt area, m²."""
        return len(self.cells) * self.cell_area

    @property
    def area_mm2(self) -> float:
        return self.area * 1e6


class _WorldClock:
    def __init__(self, world: SimWorld) -> None:
        self._world = world

    def now(self) -> float:
        return self._world.time


class SimWorld:
    """Physics, instruments and tissue for one seed."""

    def __init__(self, config: SimConfig | None = None, seed: int = 0) -> None:
        self.config = config or SimConfig()
        self.seed = seed
        self.anatomy: Anatomy = generate(self.config, seed)
        self.model = build_model(self.anatomy, self.config)
        self.data = mujoco.MjData(self.model)
        self.lock = threading.RLock()
        self._time_offset = 0.0
        m = self.model
        n_vertices = self.anatomy.points.shape[0]

        def body(name: str) -> int:
            return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name))

        def eq(name: str) -> int:
            return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, name))

        def tendon(name: str) -> int:
            return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, name))

        self.vertex_bodies = np.array([body(f"gb_{i}") for i in range(n_vertices)])
        firm = self.anatomy.firm
        n_att = len(self.anatomy.boundary)
        #: per attachment: its connect equality (firm ones) or its tendon (links), else -1
        self.attachment_eq = np.array([eq(f"att_{k}") if firm[k] else -1 for k in range(n_att)])
        self.attachment_tendon = np.array(
            [-1 if firm[k] else tendon(f"att_{k}") for k in range(n_att)]
        )
        self.grasp_eq = np.array([eq(f"grasp_{i}") for i in range(n_vertices)])
        self.bed_geoms = np.array(
            [
                mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"bed_{k}")
                for k in range(len(self.anatomy.boundary))
            ]
        )
        self.anchors = self.anatomy.anchors.copy()  # world points on the liver
        #: a cut attachment's liver-bed patch reaches this far around the fossa its vertex left
        self.bed_radius = float(m.geom_size[self.bed_geoms[0], 0]) if len(self.bed_geoms) else 0.0
        self._mocap = {
            name: int(m.body_mocapid[body(name)])
            for name in ("fbf", "fbf/shaft", "pch", "pch/shaft")
        }
        self._jaw_bodies = (body("fbf/jaw_left"), body("fbf/jaw_right"))

        steps = max(1, round(self.config.physics.control_period / m.opt.timestep))
        self._substeps = steps
        self.control_period = steps * m.opt.timestep
        self._clock = _WorldClock(self)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0xA2]))
        self.arms: dict[str, SimPSM] = {}
        centre = self.anatomy.centre
        for index, (name, arm_config) in enumerate(self.config.arms.items()):
            rcm = centre + np.asarray(arm_config.base_offset)
            base_rot = Rotation.from_euler("zx", [arm_config.base_yaw, arm_config.base_tilt])
            base = Pose(rcm, base_rot.as_matrix())
            home_world = centre + np.asarray(arm_config.home_offset)
            # The tool starts pointing from the RCM toward its home, as an inserted instrument.
            z = home_world - rcm
            z /= np.linalg.norm(z)
            x = np.cross([0.0, 1.0, 0.0], z)
            x /= np.linalg.norm(x)
            home_rot = np.column_stack([x, np.cross(z, x), z])
            home = base.inverse() @ Pose(home_world, home_rot)
            # measured_cf's noise has its own stream: reading forces never changes the course
            force_rng = np.random.default_rng(np.random.SeedSequence([seed, 0xCF, index]))
            self.arms[name] = SimPSM(
                name.upper(), arm_config, base, home, rng, self._clock, force_rng
            )
        self._arm_by_tool = {arm.tool: arm for arm in self.arms.values()}
        self.fbf.set_load_source(self.grasp_load)
        self.energy_unit = SimEnergyUnit(self._clock.now, self.config.esu.keep_alive_timeout)

        self.attached = np.ones(len(self.anatomy.boundary), dtype=bool)
        self._dwell = np.zeros(len(self.anatomy.boundary))
        self.cut_events: list[CutEvent] = []
        self.grasp_events: list[GraspEvent] = []
        self.grasped: tuple[int, ...] = ()
        self._max_opening = self.fbf.jaw.angle
        self._previous_free = self.fbf.jaw.free_angle
        self._over_tension = 0.0
        self.grasp_tension = 0.0
        self.collateral = CollateralDamage(cell_area=self.config.cut.burn_cell**2)
        self.dissection_energy = 0.0

        for k in range(min(self.config.anatomy.precut_attachments, len(self.attached))):
            self._cut(k, self.anchors[k], record=False)
        self._apply_instruments()
        mujoco.mj_forward(m, self.data)
        # Let the tissue settle under gravity so t=0 is a rested scene; the clock then starts
        # at zero (the settling is not part of any run).
        settle = round(self.config.physics.settle_time / self.control_period)
        for _ in range(settle):
            self._control_step()
        self._time_offset = float(self.data.time)

    # ------------------------------------------------------------------ time
    @property
    def time(self) -> float:
        """Simulated time, seconds, zero once the scene has settled."""
        return float(self.data.time) - self._time_offset

    def step_until(self, t: float) -> None:
        """Advance the world in control periods until ``time >= t``."""
        with self.lock:
            # A small tolerance keeps float drift from adding one extra period.
            while self.time < t - 1e-9:
                self._control_step()

    def step(self, duration: float) -> None:
        self.step_until(self.time + duration)

    # ------------------------------------------------------------------ instruments
    @property
    def fbf(self) -> SimPSM:
        return self._arm_by_tool["fbf"]

    @property
    def pch(self) -> SimPSM:
        return self._arm_by_tool["pch"]

    def _apply_instruments(self) -> None:
        d = self.data
        for tool, arm in self._arm_by_tool.items():
            position, rotation = arm.true_world_arrays()
            mid = self._mocap[tool]
            d.mocap_pos[mid] = position
            d.mocap_quat[mid] = _wxyz(rotation)
            centre, axis = arm.shaft_in_world()
            sid = self._mocap[f"{tool}/shaft"]
            d.mocap_pos[sid] = centre
            d.mocap_quat[sid] = _wxyz(_frame_with_z(axis))
        half = 0.25 * self.fbf.jaw.angle  # quaternion of a rotation by ±angle/2 about x
        left, right = self._jaw_bodies
        self.model.body_quat[left] = (math.cos(half), math.sin(half), 0.0, 0.0)
        self.model.body_quat[right] = (math.cos(half), -math.sin(half), 0.0, 0.0)

    def vertex_positions(self) -> FloatArray:
        """Current world positions of the gallbladder's flex vertices."""
        out: FloatArray = np.array(self.data.xpos[self.vertex_bodies], dtype=np.float64)
        return out

    # ------------------------------------------------------------------ the control period
    def _control_step(self) -> None:
        dt = self.control_period
        for arm in self.arms.values():
            arm.update(dt)
        self._update_grasp()
        self.energy_unit.update(self.time)
        self._apply_instruments()
        mujoco.mj_step(self.model, self.data, self._substeps)
        self._update_tension(dt)
        self._update_energy(dt)

    def _update_grasp(self) -> None:
        g = self.config.grasp
        jaw = self.fbf.jaw
        free = jaw.free_angle
        self._max_opening = max(self._max_opening, free)
        if self.grasped:
            if free > g.hold_angle + g.release_margin:
                self._release_grasp("release")
        elif self._previous_free > g.hold_angle >= free:
            # The jaws closed through the tissue's thickness: whatever lies between them is
            # caught, but only if they were open wider than the tissue before.
            if self._max_opening >= g.hold_angle + g.release_margin:
                self._try_grasp()
            self._max_opening = free
        self._previous_free = free
        stop = g.hold_angle if self.grasped else 0.0
        jaw.set_stop(stop, g.jaw_stiffness)

    def _try_grasp(self) -> None:
        g = self.config.grasp
        tool = self.fbf.true_pose_world
        local = (self.vertex_positions() - tool.position) @ tool.rotation
        inside = (
            (np.abs(local[:, 0]) <= g.half_width)
            & (np.abs(local[:, 1]) <= g.half_gap)
            & (np.abs(local[:, 2]) <= g.half_length)
        )
        candidates = np.flatnonzero(inside)
        if candidates.size == 0:
            self.grasp_events.append(GraspEvent(self.time, "miss"))
            return
        order = np.argsort(np.linalg.norm(local[candidates], axis=1), kind="stable")
        # The element under the jaws' centre comes first: the sac's material between the jaws
        # moves with that element's three vertices, and on the 5-8 mm grid the jaw volume
        # often holds one vertex alone, which left the rest of the bite free (builtin seed 30:
        # the sac folded about the one held vertex and the pull stalled at 1.2 mm true
        # deviation where the oracle's two-vertex bite reached 0.55 mm).
        under = self._element_under(local, g)
        rest = [int(v) for v in candidates[order] if int(v) not in under]
        chosen = np.array((list(under) + rest)[: g.max_vertices], dtype=np.int64)
        for v in chosen:
            e = self.grasp_eq[v]
            self.model.eq_data[e, 0:3] = 0.0
            self.model.eq_data[e, 3:6] = local[v]  # where the vertex is, in the jaw's frame
            self.data.eq_active[e] = 1
        self.grasped = tuple(int(v) for v in chosen)
        self._over_tension = 0.0
        self.grasp_events.append(GraspEvent(self.time, "grasp", self.grasped))

    def _element_under(self, local: FloatArray, g: GraspConfig) -> tuple[int, ...]:
        """The vertices of the flex triangle under the jaws' centre, nearest first.

        ``local`` holds every vertex in the jaw frame, whose origin is the jaws' centre. The
        triangle is the one whose plane the centre projects into (barycentric coordinates all
        non-negative) within the jaw volume's half-width of that plane; the nearest such
        plane wins. None (the centre is off the sheet or beyond its edge): ``()``.
        """
        tri = local[self.anatomy.triangles]  # (T, 3 vertices, 3)
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        normal = np.cross(b - a, c - a)
        area2 = np.linalg.norm(normal, axis=1)
        ok = area2 > 1e-12
        unit = normal[ok] / area2[ok, None]
        a, b, c = a[ok], b[ok], c[ok]
        height = np.einsum("ij,ij->i", a, unit)  # the centre (the origin) is -height off each plane
        p = height[:, None] * unit  # the centre projected onto each plane
        bary = np.stack([
            np.einsum("ij,ij->i", np.cross(c - b, p - b), unit),
            np.einsum("ij,ij->i", np.cross(a - c, p - c), unit),
            np.einsum("ij,ij->i", np.cross(b - a, p - a), unit),
        ], axis=1) / area2[ok, None]
        distance = np.abs(height)
        hit = (bary >= -1e-9).all(axis=1) & (distance <= g.half_width)  # on an edge: either
        if not hit.any():
            return ()
        best = np.flatnonzero(ok)[np.flatnonzero(hit)[np.argmin(distance[hit])]]
        vertices = self.anatomy.triangles[best]
        nearest = np.argsort(np.linalg.norm(local[vertices], axis=1), kind="stable")
        return tuple(int(v) for v in vertices[nearest])

    def _release_grasp(self, kind: str) -> None:
        for v in self.grasped:
            self.data.eq_active[self.grasp_eq[v]] = 0
        self.grasp_events.append(GraspEvent(self.time, kind, self.grasped, self.grasp_tension))
        self.grasped = ()
        self.grasp_tension = 0.0

    def equality_force(self, equalities: npt.ArrayLike) -> FloatArray:
        """Summed constraint force (world, N) of the given active connect equalities."""
        d = self.data
        ids = np.sort(np.asarray(equalities))
        # MuJoCo puts equality rows first, in equality-id order, three per active connect:
        # so the rows of ``ids`` follow those of the active equalities with smaller ids. This
        # runs every control period, so it avoids scanning all constraint rows.
        active = np.asarray(d.eq_active, dtype=bool)
        first = 3 * int(active[: ids[0]].sum())
        rows = d.efc_id[first: first + 3 * len(ids)]
        if rows.shape[0] == 3 * len(ids) and (rows == np.repeat(ids, 3)).all():
            forces = d.efc_force[first: first + 3 * len(ids)]
        else:
            # The rows are the last step's: an equality switched since (a cut or a grasp
            # between steps, then a read before the next step) moved them. Find them; one that
            # was off at the last step has no rows and pulled nothing then.
            found = np.flatnonzero((d.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY)
                                   & np.isin(d.efc_id, ids))
            forces = d.efc_force[found]
        return np.asarray(forces.reshape(-1, 3).sum(axis=0), dtype=np.float64)

    def grasp_load(self) -> FloatArray:
        """The force (world, N) the grasped tissue exerts on the FBF's jaws; zero when nothing
        is grasped. Each grasp equality pulls its vertex (body1) toward the jaws (body2) with
        its constraint force, and the jaws with the opposite one."""
        with self.lock:
            if not self.grasped:
                return np.zeros(3)
            return -self.equality_force(self.grasp_eq[list(self.grasped)])

    def _update_tension(self, dt: float) -> None:
        if not self.grasped:
            return
        g = self.config.grasp
        force = self.equality_force(self.grasp_eq[list(self.grasped)])
        self.grasp_tension = float(np.linalg.norm(force))
        self._over_tension = self._over_tension + dt if self.grasp_tension > g.tear_force else 0.0
        if self._over_tension >= g.tear_time:
            self._release_grasp("tear")

    def attachment_locations(self) -> FloatArray:
        """Where each connective attachment is: midway between its liver anchor and vertex."""
        vertices = self.data.xpos[self.vertex_bodies[list(self.anatomy.boundary)]]
        return np.asarray(0.5 * (vertices + self.anchors), dtype=np.float64)

    def attachment_nearest(self, point: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Distance from ``point`` to each attachment's strand, and the nearest point of each.

        An attachment is the connective tissue from its vertex to its liver anchor, and a hook
        cuts it anywhere along that strand, most often at the gallbladder's edge, where the
        strand leaves the sac. Measured to the strand's midpoint, it lay 2 mm or more outside
        the edge on the liver once the pull had taken up the slack, beyond the hook's 1.5 mm
        reach from the edge that perception shows (seed 10: 3-4 mm in every round).
        """
        vertices = self.data.xpos[self.vertex_bodies[list(self.anatomy.boundary)]]
        strand = self.anchors - vertices
        lengths2 = np.einsum("ij,ij->i", strand, strand)
        t = np.einsum("ij,ij->i", point - vertices, strand) / np.where(lengths2 > 0, lengths2, 1)
        nearest = vertices + strand * np.clip(t, 0.0, 1.0)[:, None]
        return (np.asarray(np.linalg.norm(nearest - point, axis=1), dtype=np.float64),
                np.asarray(nearest, dtype=np.float64))

    def electrode_position(self) -> FloatArray:
        return self.pch.true_world_arrays()[0]

    def _update_energy(self, dt: float) -> None:
        c = self.config.cut
        esu = self.energy_unit
        if not esu.delivering:
            self._dwell[:] = 0.0
            return
        tip = self.electrode_position()
        power = c.power_cut if esu.mode is EnergyMode.CUT else c.power_coag
        distance, locations = self.attachment_nearest(tip)
        near = (distance <= c.r_cut) & self.attached
        self._dwell = np.where(near, self._dwell + dt, 0.0)
        for k in np.flatnonzero(self._dwell >= c.t_dwell - 1e-9):
            self._cut(int(k), locations[k])
        on_liver = self.anatomy.liver_distance(tip) <= c.liver_contact
        if on_liver and float(distance.min()) > c.collateral_exclusion:
            self.collateral.energy += power * dt
            self._burn(tip)
        elif float(distance.min()) <= c.collateral_exclusion:
            self.dissection_energy += power * dt

    def _cut(self, k: int, where: FloatArray, record: bool = True) -> None:
        self.attached[k] = False
        self._dwell[k] = 0.0
        if self.attachment_eq[k] >= 0:
            self.data.eq_active[self.attachment_eq[k]] = 0
        else:
            self.model.tendon_limited[self.attachment_tendon[k]] = 0
        if self.config.cut.liver_bed == "strand" and record:
            # The bed shows where the attachment was when it was cut: under its strand, between
            # the sac's edge and the anchor. At the vertex's rest position instead, it lay up
            # to the pull's travel away from the edge, which then still lay beside plain liver
            # and looked attached to perception after every attachment was cut (seed 11).
            # (A precut attachment, cut before the first step, keeps its patch where it rests.)
            vertex = self.data.xpos[self.vertex_bodies[self.anatomy.boundary[k]]]
            self.model.geom_pos[self.bed_geoms[k]] = self.anatomy.on_liver(
                0.5 * (vertex + self.anchors[k]), BED_LIFT)[0]
        self.model.geom_group[self.bed_geoms[k]] = VISIBLE_GROUP
        if record:
            self.cut_events.append(CutEvent(self.time, k, where.copy()))

    def expose_bed(self) -> None:
        """Lay each cut attachment's liver-bed patch over the fossa its vertex has left.

        The patch is a flat ellipse on the liver from below the vertex's rest position to below
        where the vertex is now, reaching ``bed_radius`` past each end and to each side: the
        liver the gallbladder's edge covered there, now bare. (At rest it is the disc of
        ``bed_radius`` under the vertex that the patch always was.) A real gallbladder is
        attached over its whole hepatic face, so the liver between the cut line and an edge that
        the pull has drawn back is raw bed. With ``strand`` the patch stays a disc where the
        strand was cut, and the freed edge, drawn back toward the forceps as the hook goes on,
        lies beside plain liver, where perception reads it as boundary still to cut: that
        moving edge is most of a round's boundary RMSE (builtin seed 30's first round: 4.2 mm
        pooled, 0.5 mm per Scene; docs/sim.md and docs/status.md say what ``fossa`` did).

        Only with ``cut.liver_bed: fossa``, the default (with ``strand`` a patch stays the disc
        placed at its cut). Called before each render (``SimCamera.capture``, the twin's only
        renderer); it moves geoms that nothing collides with, so it never changes the physics.
        """
        if self.config.cut.liver_bed != "fossa":
            return
        m, d = self.model, self.data
        cut = np.flatnonzero(~self.attached)
        boundary = np.asarray(self.anatomy.boundary)[cut]
        for k, rest, vertex in zip(cut, self.anatomy.points[boundary],
                                   d.xpos[self.vertex_bodies[boundary]], strict=True):
            start = self.anatomy.on_liver(rest, BED_LIFT)[0]
            end = self.anatomy.on_liver(vertex, BED_LIFT)[0]
            centre, normal = self.anatomy.on_liver(0.5 * (start + end), BED_LIFT)
            along = end - start
            along -= normal * float(along @ normal)
            length = float(np.linalg.norm(along))
            if length < 1e-6:  # at rest: a disc, any in-plane axis
                along = np.cross(normal, [1.0, 0.0, 0.0])
            x = along / np.linalg.norm(along)
            rotation = np.column_stack([x, np.cross(normal, x), normal])
            g = self.bed_geoms[k]
            m.geom_pos[g] = centre
            m.geom_quat[g] = _wxyz(rotation)
            m.geom_size[g, 0] = 0.5 * length + self.bed_radius
            m.geom_rbound[g] = m.geom_size[g, 0]
            # The renderer reads the world-frame pose from data; the next step recomputes the
            # same from the model's.
            d.geom_xpos[g] = centre
            d.geom_xmat[g] = rotation.reshape(-1)

    def cut_attachment(self, k: int) -> None:
        """Release attachment ``k`` as the hook would, where its strand leaves the sac; for
        test set-ups (a state several rounds of a task would reach)."""
        with self.lock:
            if self.attached[k]:
                vertex = self.data.xpos[self.vertex_bodies[self.anatomy.boundary[k]]]
                self._cut(k, np.asarray(vertex, dtype=np.float64).copy())

    def attachment_holds(self, k: int) -> bool:
        """Whether attachment ``k``'s physics is still on (its equality or its link's limit)."""
        if self.attachment_eq[k] >= 0:
            return bool(self.data.eq_active[self.attachment_eq[k]])
        return bool(self.model.tendon_limited[self.attachment_tendon[k]])

    def _burn(self, tip: FloatArray) -> None:
        c = self.config.cut
        cell = c.burn_cell
        n = math.ceil(c.burn_radius / cell)
        ci, cj = round(tip[0] / cell), round(tip[1] / cell)
        for di in range(-n, n + 1):
            for dj in range(-n, n + 1):
                if (di * di + dj * dj) * cell * cell <= c.burn_radius**2:
                    self.collateral.cells.add((ci + di, cj + dj))

    # ------------------------------------------------------------------ test helpers
    def set_tool_pose_world(self, tool: str, pose: Pose) -> None:
        """Teleport a tool (tests): the arm's kinematics are set so the true tool is at ``pose``."""
        with self.lock:
            arm = self._arm_by_tool[tool]
            base = arm.base_in_world.inverse() @ pose
            arm.teleport(base)
            self._apply_instruments()
            mujoco.mj_forward(self.model, self.data)

    def close(self) -> None:
        """Nothing to free on the physics side (the camera frees its GL context)."""


def _wxyz(rotation: FloatArray) -> FloatArray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation).ravel())
    return quat


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    # np.cross costs ~20 µs per call through its axis handling; this runs every period.
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _frame_with_z(axis: FloatArray) -> FloatArray:
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = _cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, _cross(z, x), z])
