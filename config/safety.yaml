# The defaults of every numbered safety requirement of DESIGN §8, and where each is enforced.
#
# This file states the defaults; the code enforces them. tests/safety/test_safety_config.py
# loads it and checks every value against the code that enforces it, and the energy and arm
# limits against config/run.yaml (the run config carries those: the two must agree). Changing
# a limit means changing the code default (or config/run.yaml) and this file together.
# Which test breaks each requirement and checks the reaction: docs/safety.md.
#
# Quantities take units as in trees and run configs ("100 ms", "0.5 mm", "60 deg").

readiness:                                # §8.1: enabled, homed, no fault, expected tool
  enforced_by:
    - executive/motion.py ArmDriver.readiness (every servo_cp / jaw_servo refused otherwise)
    - executive/conditions.py ArmReady (condition arm_ready, in guards)
    - executive/monitors.py arm_health (an arm in FAULT is a latched FAULT of the run)

freshness:                                # §8.2
  max_kinematic_age: 100 ms
  max_scene_age: 300 ms
  min_boundary_points: 5
  enforced_by:
    - executive/motion.py MotionLimits.max_kinematic_age (ArmDriver refuses a step from older kinematics)
    - executive/conditions.py ArmReady, KinematicsFresh (conditions arm_ready, kinematics_fresh)
    - executive/monitors.py arm_health (safety.arm_health.max_kinematic_age in the run config)
    - executive/conditions.py SceneFresh (condition scene_fresh, max_age and min_boundary_points)
    - skills/scene_checks.py DEFAULT_MAX_SCENE_AGE (every skill's max_scene_age)

motion:                                   # §8.3
  max_step: 0.5 mm                        # per servo command...
  control_period: 100 ms                  # ...of this nominal period
  max_angular_step: 2 deg
  max_reposition_speed: 20 mm/s
  max_cut_speed: 5 mm/s                   # the hook while cutting
  enforced_by:
    - executive/motion.py limit_step inside ArmDriver (MotionLimits max_step, max_speed, max_angular_step; a skill may lower, never raise, the cap)
    - config/run.yaml arms.*.limits (max_step, max_speed)
    - skills/follow_boundary.py MAX_CUT_SPEED (the speed parameter's upper bound)

workspace:                                # §8.4: camera frame (ecm_left), refused, not clamped
  min_xyz: [-60 mm, -60 mm, 40 mm]
  max_xyz: [60 mm, 60 mm, 160 mm]
  enforced_by:
    - executive/motion.py WorkspaceEnvelope (ArmDriver raises TargetRefused)
    - skills/conditions.py InWorkspace (in_workspace, in guards)

target_sanity:                            # §8.5
  max_target_distance: 10 mm              # next target from the tip
  max_direction_angle: 60 deg             # from the boundary's local direction
  round_end_distance: 1 mm                # no boundary point further than this: round over
  enforced_by:
    - skills/boundary_targets.py target_problem (every tick, before the hook moves)
    - skills/follow_boundary.py FollowBoundaryParams (max_target_distance <= 10 mm, max_direction_angle <= 60 deg, min_distance, lookahead <= 10 mm)

pull:                                     # §8.6
  max_deviation: 0.5 mm                   # pull only until the boundary is this straight
  step: 1 mm                              # per pull step (the parameter's bound: 3 mm)
  max_step_bound: 3 mm
  max_total: 15 mm                        # cap on one pull, the skill's default (a tree sets its own)
  max_total_bound: 40 mm                  # no tree can set more (the parameter's bound)
  enforced_by:
    - skills/pull_until_linear.py (FAILURE before a step past max_total; on a lost grasp; each step inside the workspace)
    - trees/grasp_and_pull.yaml pull_straight (its own max_total), and trees/dissect_round.yaml retension

energy_interlock:                         # §8.7 (the rest of §8.7 has no number)
  tip_to_boundary: 2 mm
  hook_to_forceps: 5 mm
  deadman_required: false                 # run config safety.deadman.required; true gates energy on it
  deadman_timeout: 1 s                    # a press not refreshed this long is a release (<= 2 s)
  enforced_by:
    - executive/energy.py EnergyController (every interlock, every request and tick)
    - skills/conditions.py TipNearBoundary, HookClearOfForceps (tip_near_boundary, hook_clear_of_forceps, conditions of the energy guard)
    - executive/runner.py Runner.setup (interlocks supervisor_running, inside_energy_guard)
    - executive/deadman.py Deadman.interlock (interlock deadman_held, installed by Session.create when required)

energy_on_time:                           # §8.8
  max_continuous: 1 s
  min_off_gap: 250 ms
  max_per_round: 30 s                     # config/run.yaml; a run config without energy: gets EnergyLimits' 15 s
  max_total: 300 s                        # config/run.yaml; a run config without energy: gets EnergyLimits' 120 s
  firmware_max_on: 1000 ms
  firmware_min_gap: 200 ms
  enforced_by:
    - executive/energy.py EnergyLimits, EnergyController (request, check, end_tick)
    - config/run.yaml energy
    - skills/energize.py max_on (<= 5 s, default 1 s)
    - firmware/esu/esu.h ESU_MAX_ON_MS, ESU_MIN_GAP_MS

keep_alive:                               # §8.9
  host_period: 50 ms                      # EnergyController keep-alives while on
  serial_refresh: 40 ms                   # the serial driver's STATUS exchange
  serial_host_timeout: 150 ms             # the serial driver switches off when the executive stops
  firmware_timeout: 200 ms                # energy off with no valid frame, whatever the host does
  enforced_by:
    - executive/energy.py EnergyLimits.keepalive_period
    - executive/devices/esu_serial.py keepalive_period, host_refresh_timeout, FIRMWARE_LINK_TIMEOUT
    - firmware/esu/esu.h ESU_LINK_TIMEOUT_MS
    - config/sim.yaml esu.keep_alive_timeout (the twin's ESU)

single_energy_source:                     # §8.10: no number
  enforced_by:
    - executive/energy.py SINGLE_ENERGY_SOURCE (a built-in interlock, refused and alarmed while the pedal is pressed)
    - firmware/esu/esu.c EPEDAL (ON refused and an activation cut while the pedal pin is low)

vision_kinematics:                        # §8.11
  max_disagreement: 8 mm                  # tracked anchor vs kinematic anchor
  max_residual_age: 300 ms                # only residuals of Scenes this fresh count
  min_scenes: 2                           # consecutive measured Scenes over the limit trip it
  enforced_by:
    - executive/monitors.py vision_kinematics (default runner monitor; run config safety.vision_kinematics)

jaw:                                      # §8.12
  fbf_min: -40 deg
  fbf_max: 80 deg
  enforced_by:
    - executive/motion.py ArmDriver.jaw_servo (refuses outside the tool's own limits)
    - sim/psm.py FBF_LIMITS, executive/testing/fakes.py FBF_JAW_LIMITS (the tools' limits)

arm_health:                               # DESIGN §7 (and §8.1-8.2 for the whole run)
  max_kinematic_age: 100 ms
  enforced_by:
    - executive/monitors.py arm_health (default runner monitor; run config safety.arm_health)

hardware_arming:                          # §8.13: no number
  enforced_by:
    - executive/session.py Session.create (hardware_armed in the run config and --arm-hardware)

audit_log:                                # §8.14: no number
  enforced_by:
    - executive/recorder.py Recorder (events.jsonl, flushed per event; run.start has the tree and config SHA-256 and the monitors installed)
