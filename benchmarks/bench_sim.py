"""Benchmarks of the digital twin: physics real-time factor and stereo render rate.

Run: ``.venv/bin/python benchmarks/bench_sim.py`` (prints figures; not a test).

Each figure comes with a naive baseline measured in the same run:

* physics: the shipped control scheme (arms, grasp, ESU and tissue models updated once per
  4 ms control period, MuJoCo stepped in a batch) against updating them every 2 ms physics
  step; goal: ≥ 5× real time for the full scene, headless, no rendering.
* rendering: the shipped camera (one GL context and scene reused, colour + depth in one pass,
  the right eye only moves the camera, labels only when asked) against MuJoCo's stock
  ``Renderer`` created afresh for every frame with a separate depth pass; goal ≥ 10 stereo
  frames/s at 640×512 on 2 cores.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

import sim  # noqa: F401  (chooses MUJOCO_GL before mujoco is imported)
from executive.geometry import Pose
from sim.backend import create
from sim.config import PhysicsConfig, SimConfig

DOWN = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _busy_scene(config: SimConfig) -> tuple[object, float]:
    """A scene with the gallbladder grasped and being pulled, the hook moving, energy on."""
    backend = create(config, seed=0)
    w = backend.world
    a = w.anatomy
    target = w.vertex_positions()[(a.nu // 2) * a.nv + a.nv - 2]
    w.set_tool_pose_world("fbf", Pose(target, DOWN))
    jaw = backend.arms["psm2"].jaw
    jaw.servo_jp(1.0)
    backend.clock.sleep_until(0.2)
    jaw.servo_jp(-0.2)
    backend.clock.sleep_until(0.4)
    return backend, backend.clock.now()


class _StepTimer:
    """Times MuJoCo's own ``mj_step`` inside the twin's control loop (the rest is Python)."""

    def __init__(self) -> None:
        import mujoco

        self.seconds = 0.0
        self._mujoco = mujoco
        self._real = mujoco.mj_step

    def __getattr__(self, name: str) -> object:
        return getattr(self._mujoco, name)

    def mj_step(self, model: object, data: object, nstep: int = 1) -> None:
        start = time.perf_counter()
        self._real(model, data, nstep)
        self.seconds += time.perf_counter() - start


def physics_rtf(config: SimConfig, sim_seconds: float, timer: _StepTimer | None = None,
                stages: dict[str, float] | None = None) -> float:
    """Real-time factor of the busy scene over ``sim_seconds``; with ``stages``, MuJoCo's own
    per-stage timers are switched on and their microseconds per physics step written into it
    (with the Newton solver's mean iterations, contacts and constraint rows per step)."""
    backend, t0 = _busy_scene(config)
    if timer is not None:
        timer.seconds = 0.0
    data = backend.world.data  # type: ignore[attr-defined]
    solver_iterations: list[int] = []
    contacts: list[int] = []
    rows: list[int] = []
    if stages is not None:
        import mujoco

        # MuJoCo times its stages only with a clock callback installed; a Python one costs
        # about a microsecond per call, a few percent of a step.
        mujoco.set_mjcb_time(time.perf_counter)
        for entry in data.timer:
            entry.duration, entry.number = 0.0, 0
    arm = backend.arms["psm2"]  # type: ignore[attr-defined]
    hook = backend.arms["psm1"]  # type: ignore[attr-defined]
    start, hook_start = arm.measured_cp().value, hook.measured_cp().value
    wall = time.perf_counter()
    t = t0
    while t < t0 + sim_seconds:
        t += 0.01  # a 100 Hz tick, as the executive's runner
        s = (t - t0) / sim_seconds
        arm.servo_cp(start.with_position(start.position + np.array([0.0, -0.01 * s, 0.0])))
        hook.servo_cp(hook_start.with_position(hook_start.position + np.array([0.005 * s, 0, 0])))
        backend.energy_unit.keep_alive()  # type: ignore[attr-defined]
        backend.clock.sleep_until(t)  # type: ignore[attr-defined]
        if stages is not None:
            solver_iterations.append(int(data.solver_niter[0]))
            contacts.append(int(data.ncon))
            rows.append(int(data.nefc))
    elapsed = time.perf_counter() - wall
    if stages is not None:
        import mujoco

        mujoco.set_mjcb_time(None)
        steps = max(1, data.timer[mujoco.mjtTimer.mjTIMER_STEP].number)
        for member in mujoco.mjtTimer.__members__.values():
            if int(member) < len(data.timer) and data.timer[int(member)].number:
                name = member.name.removeprefix("mjTIMER_").lower()
                stages[name] = 1e6 * data.timer[int(member)].duration / steps
        stages["solver iterations"] = float(np.mean(solver_iterations))
        stages["contacts"] = float(np.mean(contacts))
        stages["constraint rows"] = float(np.mean(rows))
    backend.close()  # type: ignore[attr-defined]
    return sim_seconds / elapsed


def render_rate(frames: int, **kinds: bool) -> float:
    backend = create(seed=0)
    backend.camera.capture(**kinds)  # the context is made on first use; not timed
    wall = time.perf_counter()
    for _ in range(frames):
        backend.world.step(0.01)
        backend.camera.capture(**kinds)
    elapsed = time.perf_counter() - wall
    backend.world.step(0.0)
    backend.close()
    return frames / elapsed


def naive_render_rate(frames: int) -> float:
    """Stock mujoco.Renderer made per frame; RGB left, depth left (second pass), RGB right."""
    import mujoco

    backend = create(seed=0)
    m, d = backend.world.model, backend.world.data
    cfg = backend.world.config.camera
    wall = time.perf_counter()
    for _ in range(frames):
        backend.world.step(0.01)
        renderer = mujoco.Renderer(m, cfg.height, cfg.width)
        renderer.update_scene(d, "ecm_left")
        renderer.render()
        renderer.enable_depth_rendering()
        renderer.render()
        renderer.disable_depth_rendering()
        renderer.update_scene(d, "ecm_right")
        renderer.render()
        renderer.close()
    elapsed = time.perf_counter() - wall
    backend.close()
    return frames / elapsed


def main() -> None:
    print(f"cores: {os.cpu_count()}, MUJOCO_GL={os.environ.get('MUJOCO_GL')}")
    shipped = SimConfig()
    naive = SimConfig(physics=PhysicsConfig(control_period=shipped.physics.timestep))
    rtf = physics_rtf(shipped, 3.0)
    rtf_naive = physics_rtf(naive, 3.0)
    print(
        f"physics, full scene (grasp + pull + moving hook, 100 Hz ticks): "
        f"{rtf:.1f}x real time (goal >= 5x); control every physics step: {rtf_naive:.1f}x; "
        f"ratio {rtf / rtf_naive:.2f}"
    )
    # Where the shipped loop's time goes: MuJoCo's step alone bounds the factor from above.
    import sim.world

    timer = _StepTimer()
    real_module = getattr(sim.world, "mujoco")  # noqa: B009  (patched, then restored)
    setattr(sim.world, "mujoco", timer)  # noqa: B010
    try:
        timed = physics_rtf(shipped, 3.0, timer)
    finally:
        setattr(sim.world, "mujoco", real_module)  # noqa: B010
    wall = 3.0 / timed
    print(
        f"  of its wall time, mj_step {100 * timer.seconds / wall:.0f} % "
        f"({1e6 * timer.seconds / (3.0 / shipped.physics.timestep):.0f} us per "
        f"{1e3 * shipped.physics.timestep:.0f} ms step: MuJoCo alone would run "
        f"{3.0 / timer.seconds:.1f}x), the twin's Python control the rest"
    )
    # Where mj_step's own time goes (MuJoCo's stage timers; the clock callback slows it a little).
    stages: dict[str, float] = {}
    physics_rtf(shipped, 1.0, stages=stages)
    step = stages["step"]
    split = ", ".join(f"{name} {stages[name]:.0f} us ({100 * stages[name] / step:.0f} %)"
                      for name in ("constraint", "position", "pos_make", "pos_collision",
                                   "pos_kinematics", "velocity") if name in stages)
    print(
        f"  mj_step {step:.0f} us per step with its timers on: {split}; Newton "
        f"{stages['solver iterations']:.1f} iterations, {stages['contacts']:.0f} contacts, "
        f"{stages['constraint rows']:.0f} constraint rows per step"
    )
    rgb = render_rate(30, depth=False, labels=False, keypoints=False)
    stereo = render_rate(30, depth=True, labels=False, keypoints=True)
    full = render_rate(30, depth=True, labels=True, keypoints=True)
    base = naive_render_rate(10)
    print(f"stereo RGB only (640x512): {rgb:.1f} frames/s")
    print(
        f"stereo RGB + left depth + keypoints: {stereo:.1f} frames/s (goal >= 10); "
        f"naive (fresh Renderer per frame, separate depth pass): {base:.1f} frames/s; "
        f"ratio {stereo / base:.1f}"
    )
    print(f"stereo RGB + depth + labels + keypoints: {full:.1f} frames/s")


if __name__ == "__main__":
    main()
