"""Abort latency: from the operator's command to the energy unit's ``off()`` call.

DESIGN §7: abort reaches the energy unit and the arms directly from the operator's input path,
not on the next tick. This measures how long that takes on a running tree — energy on, both
arms sweeping, ticks at 10 Hz on the wall clock in their own thread, the audit log written to
disk — with each abort issued from another thread at a random instant of the tick period:

* ``reader``: the ``--commands`` path. The line ``abort`` is written into a pipe; the
  :class:`~executive.operator_input.OperatorInput` thread reads, parses and dispatches it, and
  the supervisor makes safe in that thread. Latency from just before ``os.write``.
* ``api``: :meth:`Supervisor.abort` called from another thread (the console keys' path, and
  the ROS 2 bridge's).
* ``baseline``: what abort would cost if it only set a flag that the tick loop reads at the
  start of its next tick (simulated here: the tick thread sees the flag and calls abort).

Each latency runs from the command to the first :meth:`EnergyUnit.off` call, stamped with
``time.perf_counter_ns`` on entry by the unit itself. After each abort the run is reset and
restarted; energy comes back at the next tick, and the next abort follows at a random instant.
About 0.1 s per abort, so the default 3 × 1000 aborts take about five minutes. Run:

    .venv/bin/python benchmarks/bench_abort.py [--aborts 1000] [--modes reader,api,baseline]

Goal: p99 ≤ 2 ms in-process (reader and api). The interpreter's GIL switch interval decides the
tail: a reader woken by its line waits for the GIL while a tick runs, up to the switch interval
(5 ms by default). ``surgex run`` shortens it to 1 ms while an operator input is attached
(:func:`~executive.operator_input.favour_operator_threads`), and so does this benchmark unless
``--switch-interval-ms`` says otherwise (``--switch-interval-ms 5`` measures Python's default).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import random
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from executive import registry
from executive.blackboard import Blackboard
from executive.builder import build_tree
from executive.clock import WallClock
from executive.devices.interfaces import EnergyMode
from executive.energy import EnergyController, EnergyLimits
from executive.geometry import Pose
from executive.motion import ArmDriver
from executive.operator_input import CommandDispatcher, OperatorInput, favour_operator_threads
from executive.recorder import Recorder
from executive.runner import Runner
from executive.runtime import Runtime
from executive.skill import Skill
from executive.supervisor import Autonomy, CommandSource, RunState, Supervisor
from executive.testing.fakes import FakeArm, FakeEnergyUnit, FakeJaw
from executive.testing.harness import RIG_REGISTRATIONS, RIG_START
from executive.tree.loader import load_tree
from executive.tree.units import Duration, Length

RATE_HZ = 10.0

TREE = """
name: bench_abort
version: 1
root:
  guard:
    name: energy_zone
    energy: true
    conditions:
      - condition: arm_ready
        params: {arm: psm1}
    child:
      parallel:
        name: cut
        policy: one
        children:
          - skill: sweep
            name: sweep_hook
            params: {arm: psm1}
          - skill: sweep
            name: sweep_forceps
            params: {arm: psm2, period: 3 s}
          - skill: energize
            params: {mode: cut, max_on: 5 s}
"""


class SweepParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    arm: str
    amplitude: Length = 0.002
    period: Duration = 2.0


class Sweep(Skill[SweepParams]):
    """Servo the tip to and fro along camera x, forever: arms moving during every abort."""

    Params = SweepParams
    motion = True

    def on_start(self) -> None:
        self.centre = self.arm(self.params.arm).measured_cp().position.copy()

    def on_tick(self) -> Status:
        arm = self.arm(self.params.arm)
        phase = 2.0 * math.pi * self.now() / self.params.period
        target = self.centre + np.array([self.params.amplitude * math.sin(phase), 0.0, 0.0])
        arm.servo_cp(arm.measured_cp().with_position(target), max_speed=0.01)
        return Status.RUNNING


class TimedEnergyUnit(FakeEnergyUnit):
    """A recording ESU whose ``off()`` stamps its entry once armed, before anything else."""

    def __init__(self, clock: WallClock) -> None:
        super().__init__(clock)
        self.energised = threading.Event()
        self.switched_off = threading.Event()
        self.off_ns = 0
        self.was_on = False
        self._armed = False

    def arm_stamp(self) -> None:
        self.switched_off.clear()
        self._armed = True

    def on(self, mode: EnergyMode) -> None:
        super().on(mode)
        self.energised.set()

    def off(self) -> None:
        stamp = time.perf_counter_ns()
        armed, self._armed = self._armed, False
        was_on = self.energised.is_set()
        super().off()
        self.energised.clear()
        if armed:
            self.off_ns, self.was_on = stamp, was_on
            self.switched_off.set()


class Bench:
    """One running tree on fake devices and the wall clock, ticked in a thread at 10 Hz."""

    def __init__(self, folder: Path) -> None:
        clock = WallClock()
        self.clock = clock
        loaded = load_tree(_write(folder / "tree.yaml", TREE))
        self.recorder = Recorder(folder, clock)
        arms = {
            "psm1": FakeArm(clock, "PSM1", "pch", pose=RIG_REGISTRATIONS["psm1"]
                            @ Pose.from_translation(RIG_START["psm1"])),
            "psm2": FakeArm(clock, "PSM2", "fbf", jaw=FakeJaw(clock),
                            pose=RIG_REGISTRATIONS["psm2"] @ Pose.from_translation(
                                RIG_START["psm2"])),
        }
        self.unit = TimedEnergyUnit(clock)
        limits = EnergyLimits(max_continuous=5.0, min_off_gap=0.0, max_per_round=1e5,
                              max_total=1e6)
        energy = EnergyController(self.unit, clock, limits, self.recorder)
        runtime = Runtime(clock=clock, arms={}, energy=energy,
                          blackboard=Blackboard(loaded.blackboard, clock=clock.now),
                          events=self.recorder)
        runtime.arms = {
            name: ArmDriver(arm, RIG_REGISTRATIONS[name], clock, gate=runtime.gate,
                            recorder=self.recorder, expected_tool=arm.tool)
            for name, arm in arms.items()
        }
        self.supervisor = Supervisor(runtime.make_safe, runtime.release,
                                     autonomy=Autonomy.FULL, events=self.recorder)
        self.runner = Runner(build_tree(loaded), runtime, self.supervisor, rate_hz=RATE_HZ)
        self.runner.setup()
        self.dispatcher = CommandDispatcher(self.supervisor, events=self.recorder)
        # off() runs at the start of an abort, before the state latches: a restart waits for it.
        self.aborted = threading.Event()
        self.restart_requested = threading.Event()
        self.supervisor.add_listener(
            lambda old, new, reason: self.aborted.set() if new is RunState.ABORTED else None)
        self.flag_ns: int | None = None  # the baseline's abort flag, read at the next tick
        self.ticked = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._tick_loop, name="tick-loop", daemon=True)

    def _tick_loop(self) -> None:
        deadline = self.clock.now()
        while not self._stop.is_set():
            if self.flag_ns is not None:
                self.flag_ns = None
                self.supervisor.abort(CommandSource.CONSOLE, "abort flag seen at the tick")
            if self.restart_requested.is_set() and self.supervisor.state is RunState.ABORTED:
                # Halt the aborted tree and start over in this tick: every abort meets a tree
                # that started cleanly (a skill refused by the abort's inhibit would have
                # failed, with nothing left to request energy).
                self.restart_requested.clear()
                self.runner.halt("benchmark restart")
                self.supervisor.reset(CommandSource.API)
                self.supervisor.start(CommandSource.API)
            self.runner.tick_once()
            with self.ticked:
                self.ticked.notify_all()
            deadline += self.runner.period
            self.clock.sleep_until(deadline)

    def start(self) -> None:
        self.supervisor.start(CommandSource.API)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.runner.halt("benchmark end")
        self.runner.runtime.make_safe("benchmark end")
        self.recorder.close()

    def restart(self) -> None:
        """After an abort: the next tick halts the tree, resets, starts and grants energy."""
        if not self.aborted.wait(2.0):
            raise RuntimeError("the abort did not latch within 2 s")
        self.aborted.clear()
        self.restart_requested.set()


class StampedReader(OperatorInput):
    """The real reader, stamping when each line has been read (splits wake-up from dispatch)."""

    read_ns = 0

    def _handle(self, line: str) -> None:
        self.read_ns = time.perf_counter_ns()
        super()._handle(line)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def measure(
    bench: Bench, mode: str, aborts: int, rng: random.Random, wake_ms: list[float]
) -> list[float]:
    """Latencies in milliseconds, one per abort; for the reader, ``wake_ms`` gets the part
    from ``os.write`` to the reader thread holding the line (thread wake-up and the GIL)."""
    period = bench.runner.period
    pipe_r, pipe_w = os.pipe()
    reader = StampedReader(bench.dispatcher, pipe_r).start() if mode == "reader" else None
    latencies: list[float] = []
    skipped = 0
    try:
        while len(latencies) < aborts:
            if not bench.unit.energised.wait(2.0):
                raise RuntimeError("energy did not come back on after a restart")
            time.sleep(rng.uniform(0.0, period))  # a random instant of the tick period
            bench.unit.arm_stamp()
            t0 = time.perf_counter_ns()
            if mode == "reader":
                os.write(pipe_w, b"abort\n")
            elif mode == "api":
                bench.supervisor.abort(CommandSource.API, "benchmark abort")
            else:
                bench.flag_ns = t0
            if not bench.unit.switched_off.wait(2.0):
                raise RuntimeError(f"{mode}: energy was not switched off within 2 s")
            latency = (bench.unit.off_ns - t0) / 1e6
            bench.restart()
            if not bench.unit.was_on:
                skipped += 1  # energy had gone off for another reason first; not an abort
                continue
            latencies.append(latency)
            if reader is not None:
                wake_ms.append((reader.read_ns - t0) / 1e6)
            if len(latencies) % 200 == 0:
                print(f"  {mode}: {len(latencies)}/{aborts}", file=sys.stderr, flush=True)
    finally:
        if reader is not None:
            reader.stop()
        os.close(pipe_w)
        os.close(pipe_r)
    if skipped:
        print(f"  {mode}: {skipped} trials skipped (energy already off)", file=sys.stderr)
    return latencies


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.ceil(q * len(ordered)) - 1)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--aborts", type=int, default=1000)
    parser.add_argument("--modes", default="reader,api,baseline")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--switch-interval-ms", type=float, default=None,
                        help="the GIL switch interval; default: what surgex run sets while an "
                             "operator input is attached (favour_operator_threads, 1 ms)")
    args = parser.parse_args()
    if args.switch_interval_ms is None:
        favour_operator_threads()
    else:
        sys.setswitchinterval(args.switch_interval_ms / 1e3)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = set(modes) - {"reader", "api", "baseline"}
    if unknown:
        parser.error(f"unknown modes {sorted(unknown)}")
    rng = random.Random(args.seed)
    results: dict[str, list[float]] = {}
    wake_ms: list[float] = []
    with tempfile.TemporaryDirectory(prefix="bench-abort-") as folder, \
            registry.skills.temporarily("sweep", Sweep):
        bench = Bench(Path(folder))
        bench.start()
        try:
            for mode in modes:
                results[mode] = measure(bench, mode, args.aborts, rng, wake_ms)
        finally:
            bench.stop()
        ticks = bench.runner.stats.summary()

    print(f"abort latency, command -> EnergyUnit.off() entry; {args.aborts} aborts per path at "
          f"random instants; ticks at {RATE_HZ:g} Hz on the wall clock in their own thread")
    print(f"python {platform.python_version()} on {platform.machine()}, "
          f"{os.cpu_count()} CPUs, GIL switch interval {1e3 * sys.getswitchinterval():g} ms; "
          f"tick compute p50 {ticks.get('compute_p50_ms', 0):.2f} ms, "
          f"max {ticks.get('compute_max_ms', 0):.2f} ms")
    labels = {"reader": "operator input (pipe -> reader thread)",
              "api": "Supervisor.abort from another thread",
              "baseline": "baseline: flag read at the next tick"}
    print(f"  {'path':<42}{'p50 ms':>10}{'p99 ms':>10}{'max ms':>10}{'mean ms':>10}")
    for mode, values in results.items():
        print(f"  {labels[mode]:<42}{percentile(values, 0.5):>10.3f}"
              f"{percentile(values, 0.99):>10.3f}{max(values):>10.3f}"
              f"{statistics.fmean(values):>10.3f}")
    if wake_ms:
        dispatch = [total - wake for total, wake in zip(results["reader"], wake_ms, strict=True)]
        print(f"  {'  of which: write -> reader holds the line':<42}"
              f"{percentile(wake_ms, 0.5):>10.3f}{percentile(wake_ms, 0.99):>10.3f}"
              f"{max(wake_ms):>10.3f}{statistics.fmean(wake_ms):>10.3f}")
        print(f"  {'  of which: parse + dispatch -> off()':<42}"
              f"{percentile(dispatch, 0.5):>10.3f}{percentile(dispatch, 0.99):>10.3f}"
              f"{max(dispatch):>10.3f}{statistics.fmean(dispatch):>10.3f}")
    print(f"  load average during the run: {os.getloadavg()[0]:.2f} "
          "(other processes delay thread wake-ups; compare figures from one quiet machine)")
    if "baseline" in results:
        base50, base99 = percentile(results["baseline"], 0.5), percentile(results["baseline"], 0.99)
        for mode in ("reader", "api"):
            if mode in results:
                p50, p99 = percentile(results[mode], 0.5), percentile(results[mode], 0.99)
                print(f"  ratio baseline / {mode}: p50 {base50 / p50:.0f}x, "
                      f"p99 {base99 / p99:.0f}x")
    for mode in ("reader", "api"):
        if mode in results:
            p99 = percentile(results[mode], 0.99)
            print(f"  goal p99 <= 2 ms ({mode}): {'met' if p99 <= 2.0 else 'NOT met'} "
                  f"({p99:.3f} ms)")


if __name__ == "__main__":
    main()
