# One dissection round with the PCH (PSM1), the FBF (PSM2) holding the gallbladder
# (Oh et al., IROS 2025, Section III-D): re-tension if the boundary has bowed again since the
# last pull, bring the hook to the boundary's first point (clockwise from the centre), then
# follow the boundary with targets chosen online while monopolar energy is requested, inside
# the energy interlocks (hook within 2 mm of the boundary, 5 mm clear of the forceps, fresh
# data, arm ready). An interrupted round backs the hook off, waits for a new Scene and tries
# once more. The round ends when no boundary point lies more than 1 mm ahead.
name: dissect_round
version: 1
description: Re-tension if needed, hook to the boundary start, follow the boundary with energy.

blackboard:
  cut_speed: 3 mm/s          # DESIGN §8.3: at most 5 mm/s while cutting
  reposition_speed: 5 mm/s

root:
  retry:
    name: round_attempts
    attempts: 2
    recovery:
      sequence:
        name: recover_round
        children:
          - timeout:
              duration: 10 s
              child:
                skill: retract
                name: back_off_hook
                params: {arm: psm1, distance: 3 mm, along: "-z", speed: 5 mm/s}
          - timeout:
              duration: 3 s
              child:
                skill: wait_for_scene
                name: fresh_boundary
                params: {max_age: 300 ms, min_points: 5, new: true}
    child:
      sequence:
        name: round
        children:
          # Re-tension is tried, not required: once part of the boundary is cut, what is left
          # may not straighten under 5 mm more pull (twin seed 10: 1.5-3 mm round after round,
          # and every round failed there), and the rounds follow the boundary online.
          - force_success:
              child:
                selector:
                  name: tension
                  memory: true            # once re-tensioning starts it pulls to 0.5 mm
                  children:
                    - condition: boundary_linear
                      name: still_linear
                      params: {max_deviation: 1 mm}
                    - timeout:
                        duration: 60 s
                        child:
                          skill: pull_until_linear
                          name: retension
                          # Past its best it goes back there and accepts 1 mm, as the first pull
                          # does (grasp_and_pull.yaml): pulling on to the cap every round added
                          # tension round after round until the grasp tore (twin seed 12).
                          params: {arm: psm2, along: "-z", max_deviation: 0.5 mm, max_total: 5 mm,
                                   outlier: 6 mm, outlier_jump: 1.5 mm, accept_deviation: 1 mm,
                                   overshoot: 0.3 mm, overshoot_steps: 2, plateau_steps: 3,
                                   plateau_gain: 0.05 mm}
                    # The extra pull could not bring it under 0.5 mm (what remains of the boundary
                    # after a round is shorter and held at its cut end): still straight enough to
                    # cut along, the same 1 mm that decides whether to re-tension at all.
                    - condition: boundary_linear
                      name: linear_enough
                      params: {max_deviation: 1 mm}

          - timeout:
              duration: 20 s
              child:
                skill: approach
                name: hook_to_boundary_start
                params:
                  arm: psm1
                  target: boundary_start
                  along: "+z"               # down the shaft (aligned, turned by view_tilt)
                  offset: 0 mm
                  # The last 10 mm along the shaft, straight to their start before: the hook
                  # turned by align's view_tilt points its shaft up to 60 deg off the normal,
                  # and the nearest point of the unbounded line lay out of view (seed 96).
                  standoff: 10 mm
                  speed: $reposition_speed
                  tolerance: 0.5 mm
                  # where the interlock's 5 mm forceps clearance holds (the same clearance as
                  # follow_boundary's first target below)
                  clear_of: psm2
                  clearance: 8 mm
                  # The first point that may still be attached (skills/dissection_map.py):
                  # not a stretch already cut over, not free edge that moved off where the
                  # boundary was attached (twin seed 46: the rounds re-cut one stretch, and
                  # the last attachment, 4.8 mm past it, was never reached).
                  dissected: {}
                  # The hook hides the start it steers to and the first point jumps to another
                  # piece and back (seed 43: "target unstable" eleven times). Off until the map
                  # above: without it, staying on the piece re-followed free edge with energy,
                  # on the liver (seed 43: collateral 8 -> 124 mm^2; docs/skills.md).
                  stay_on_piece: true
                  # as follow_boundary's below: a start within 5 mm of where the hook was last
                  # seen is reached on the converged bias
                  blind_travel: 5 mm

          - guard:
              name: energy_interlocks
              energy: true
              conditions:
                - condition: arm_ready
                  params: {arm: psm1}
                - condition: scene_fresh
                  params: {max_age: 300 ms, min_boundary_points: 5}
                - condition: tip_near_boundary
                  params: {arm: psm1, max_distance: 2 mm}
                - condition: hook_clear_of_forceps
                  params: {hook_arm: psm1, forceps_arm: psm2, min_distance: 5 mm}
              child:
                parallel:
                  name: cut_along_boundary
                  policy: one               # the boundary's end ends the cut
                  children:
                    - timeout:
                        duration: 60 s
                        child:
                          skill: follow_boundary
                          params:
                            arm: psm1
                            lookahead: 1 cm
                            min_distance: 1 mm
                            cone: 60 deg
                            speed: $cut_speed
                            clear_of: psm2
                            clearance: 8 mm
                            # and end the round 6 mm from the forceps, before the 5 mm interlock
                            # cuts it (seeds 28, 46: first rounds failed at 4.96 mm)
                            clearance_ahead: 6 mm
                            # Start where approach brought the hook: standing on the start hides
                            # it, and the first point can jump to another piece (twin seed 24:
                            # 33 mm away, 17 rounds failed at their first move).
                            start_at_tip: 2 mm
                            # the last attachment needs the cut's 0.2 s dwell
                            end_dwell: 0.4 s
                            # targets only where the boundary may still be attached
                            dissected: {}
                            # The hook's tip goes under the edge it cuts and the rest of it
                            # lies behind the sac: with one keypoint left its track coasts out
                            # (seed 40: 14 rounds failed "lost track"). On the converged bias
                            # the tip may go on 5 mm from where it was last measured.
                            blind_travel: 5 mm
                    - skill: energize
                      # trace: where energy went, into the dissection map, for the next round
                      # and for `separated`
                      params: {mode: cut, max_on: 1 s, trace: psm1}
