# Grasp the gallbladder with the FBF (PSM2) and pull until the boundary is nearly straight
# (Oh et al., IROS 2025, Section III-C): align the forceps parallel to the local surface frame,
# approach the grasp point along the forceps' -x (through the surface), grasp, and pull along
# its -z (tangential to the surface, away from the boundary) until the boundary's deviation
# stays below 0.5 mm. A failed grasp is released, the forceps lifted off along +x and a new
# Scene awaited before the next attempt.
#   surgex run trees/grasp_and_pull.yaml --backend sim
name: grasp_and_pull
version: 1
description: Align the FBF to the surface, grasp the gallbladder (3 attempts), pull it straight.

blackboard:
  # How far past the Scene's grasp point the jaws go, along -x. 0 mm, not 1 mm: the FBF's
  # tracked Center is lifted from the jaw surface, 1.3-1.6 mm nearer the camera than the true
  # Center, so the corrected tip already lands that much deeper (seed 4: 1 mm put the jaws
  # 2.9 mm under the nearest vertex, outside the 2.5 mm grasp box: "nothing held", 3 times).
  grasp_depth: 0 mm
  approach_speed: 5 mm/s
  pull_step: 1 mm

root:
  guard:
    name: forceps_ready
    conditions:
      - condition: arm_ready
        params: {arm: psm2}
      - condition: scene_fresh       # fresh data; the boundary is the skills' to check
        params: {max_age: 300 ms, min_boundary_points: 0}
      - condition: in_workspace
        params: {arm: psm2}
    child:
      sequence:
        name: grasp_and_pull
        children:
          # Seen before the forceps moves; during the approach and grasp the forceps covers
          # part of the gallbladder, and each skill checks its own target in every Scene.
          - condition: scene_fresh
            name: boundary_seen
            params: {max_age: 300 ms, min_boundary_points: 5}
          - timeout:
              duration: 20 s
              child:
                skill: align
                name: align_forceps
                params: {arm: psm2, role: grasp, max_rate: 15 deg/s, tolerance: 2 deg}

          - retry:
              name: grasp_attempts
              attempts: 3
              recovery:
                sequence:
                  name: recover_grasp
                  children:
                    - timeout:
                        duration: 5 s
                        child:
                          skill: release
                          name: open_jaws
                          params: {arm: psm2, open_angle: 60 deg}
                    - timeout:
                        duration: 10 s
                        child:
                          skill: retract
                          name: lift_forceps
                          # clear of the sac: a missed bite leaves the closed jaws inside it,
                          # where the Center anchor is hidden, so 5 mm was not enough (seed 4)
                          # shortened at the workspace: failed approaches that never went down
                          # lifted it 10 mm each, to the near plane (builtin seed 198)
                          params: {arm: psm2, distance: 10 mm, along: "+x", speed: 5 mm/s,
                                   min_distance: 2 mm}
                    - timeout:
                        duration: 3 s
                        child:
                          skill: wait_for_scene
                          name: fresh_view
                          params: {max_age: 300 ms, min_points: 5, new: true}
              child:
                sequence:
                  name: approach_and_grasp
                  children:
                    # The FBF's tracked anchor (Center) lies between the jaws: it is measured
                    # only with the jaws (nearly) closed. So the forceps comes down the approach
                    # line with the jaws closed (tracked; the bias estimate converges), opens
                    # them 5 mm short of the goal and descends the rest on the converged bias
                    # (blind_travel bounds it). The grasp point is latched at the start: the
                    # approaching forceps covers the gallbladder and drags the Scene's grasp
                    # point with it, while nothing moves the tissue before the grasp.
                    - timeout:
                        duration: 30 s
                        child:
                          skill: approach
                          name: approach_grasp_point
                          params:
                            arm: psm2
                            target: grasp_point
                            target_mode: latch
                            along: "-x"
                            offset: $grasp_depth
                            # A bite that closed on nothing is retried 1 mm deeper, up to 2 mm
                            # (builtin seed 160: nine bites closed 2.6 mm above the sac, 0.1 mm
                            # outside the jaws' reach, each retry at the same depth).
                            deeper_per_miss: 1 mm
                            max_deeper: 2 mm
                            speed: $approach_speed
                            tolerance: 0.5 mm
                            jaw: 0 deg
                            acquire_time: 2 s
                            open_jaw: 60 deg
                            open_within: 5 mm
                            blind_travel: 8 mm
                    - timeout:
                        duration: 5 s
                        child:
                          skill: grasp
                          name: grasp_gallbladder
                          params: {arm: psm2, open_angle: 60 deg, close_angle: 0 deg, settle: 0.5 s}

          # The pull that cannot bring the boundary under 1 mm while the grasp holds leaves the
          # forceps at its best pull (the cap, or past its best): accept a bowed boundary there
          # rather than fail the task, and say so. The rounds follow the boundary online (1 cm
          # lookahead, 60 deg cone) and do not need it straight. Builtin twin seed 127 (tenth
          # evaluation): capped at 20 mm while still straightening, 1.25 mm at its best (truly
          # 1.49 mm, 0.72 N of the 1.2 N tear), and the run failed with nothing cut. Not on a
          # torn grasp (`holding`), and not above 2.5 mm, under the paper's 3 mm outlier.
          - selector:
              name: tension_or_best_pull
              memory: true
              children:
                - timeout:
                    duration: 60 s
                    child:
                      skill: pull_until_linear
                      name: pull_straight
                      params:
                        arm: psm2
                        along: "-z"
                        max_deviation: 0.5 mm
                        step: $pull_step
                        # The twin's largest bows (5 mm mean deviation) need 15-20 mm (docs/sim.md).
                        max_total: 20 mm
                        settle_frames: 3
                        # The twin's bows reach 5 mm (seed 3 reads 3.0-3.4 mm before the pull): an
                        # absolute 3 mm outlier test took no step at all. Above any real bow, and
                        # perception spikes caught as jumps from the recent median instead.
                        outlier: 6 mm
                        outlier_jump: 1.5 mm
                        # Not every boundary straightens to 0.5 mm: in the twin the deviation bottoms
                        # out at 0.4-1 mm on many seeds, then rises as the pull goes on. Past its best
                        # (two steps 0.3 mm above it) or at the cap, the forceps goes back to the best
                        # pull and accepts it below 1 mm, the re-tension threshold of the rounds, which
                        # follow the boundary online and do not need it straight. The event says so.
                        accept_deviation: 1 mm
                        overshoot: 0.3 mm
                        overshoot_steps: 2
                        # Three steps that lowered the best by under 0.05 mm, with that best below
                        # 1 mm: more tension no longer straightens it and only brings the tear nearer
                        # (twin seed 20 read 0.57-0.60 mm for six steps and tore at 19 mm).
                        plateau_steps: 3
                        plateau_gain: 0.05 mm
                        # A grasp that tore here is pulled 2 mm less far on the next attempt (twin
                        # seed 83 tore twice at 19-20 mm): the same tissue tears at the same tension.
                        tear_margin: 2 mm
                - sequence:
                    name: accept_bowed_boundary
                    children:
                      - condition: holding
                        name: still_holding
                        params: {arm: psm2}
                      - condition: boundary_linear
                        name: bowed_but_followable
                        params: {max_deviation: 2.5 mm}
