# Autonomous dissection in robotic cholecystectomy (Oh et al., IROS 2025): the FBF (PSM2,
# left) grasps the gallbladder and pulls the boundary straight; the PCH (PSM1, right) is
# aligned orthogonal to the surface and, after the surgeon's checkpoint, dissects round after
# round until the gallbladder is separated from the liver; then both arms retract.
#   surgex run trees/cholecystectomy_dissection.yaml --backend sim --autonomy supervised
name: cholecystectomy_dissection
version: 1
description: Grasp and pull with the FBF, then dissect with the PCH until separated; retract.

include:
  grasp_and_pull: grasp_and_pull.yaml
  dissect_round: dissect_round.yaml

blackboard:
  # A regrasp away from what is left (round_while_attached): the skeleton point this much
  # nearer it than the skeleton's farthest, and no nearer than away_min (the start's 8 mm
  # from the forceps and the jaws' reach of their keypoints).
  away_margin: 3 mm
  away_min: 12 mm

root:
  sequence:
    name: cholecystectomy_dissection
    children:
      # The boundary must be seen before anything moves; while the forceps approaches and
      # grasps it covers part of the gallbladder, so "boundary visible" is a precondition here,
      # not a guard over the whole preparation: the skills check their own targets on every
      # Scene (and fail into grasp_attempts' recovery), the guard keeps the data fresh.
      - condition: scene_fresh
        name: boundary_seen
        params: {max_age: 300 ms, min_boundary_points: 5}
      - guard:
          name: ready_to_start
          conditions:
            - condition: arm_ready
              params: {arm: psm1}
            - condition: arm_ready
              params: {arm: psm2}
            - condition: scene_fresh       # fresh data; the boundary is the skills' to check
              params: {max_age: 300 ms, min_boundary_points: 0}
            - condition: in_workspace
              params: {arm: psm1}
            - condition: in_workspace
              params: {arm: psm2}
          child:
            sequence:
              name: prepare
              children:
                # A grasp that tears during the pull (twin seed 20, at 19 mm) ended the run:
                # open and lift the empty jaws and grasp and pull once more. Three attempts, not
                # two: builtin seed 133 (tenth evaluation) spent its first on three missed bites
                # and its second tore at 11.9 mm; a third pulls 2 mm short of the tear
                # (tear_margin) and may accept the bowed boundary there (grasp_and_pull.yaml).
                - retry:
                    name: grasp_and_pull_attempts
                    attempts: 3
                    recovery:
                      sequence:
                        name: recover_torn_grasp
                        children:
                          - timeout:
                              duration: 5 s
                              child:
                                skill: release
                                name: open_torn_jaws
                                params: {arm: psm2, open_angle: 60 deg}
                          - timeout:
                              duration: 10 s
                              child:
                                skill: retract
                                name: lift_torn_forceps
                                # shortened at the workspace: failed approaches that never went down
                                # lifted it 10 mm each, to the near plane (builtin seed 198)
                                params: {arm: psm2, distance: 10 mm, along: "+x", speed: 5 mm/s,
                                         min_distance: 2 mm}
                          - timeout:
                              duration: 3 s
                              child:
                                skill: wait_for_scene
                                name: view_after_tear
                                params: {max_age: 300 ms, min_points: 5, new: true}
                    child:
                      subtree: grasp_and_pull
                - timeout:
                    duration: 20 s
                    child:
                      skill: align
                      name: align_hook
                      # Orthogonal to the surface, turned by up to 40 deg to where the camera
                      # sees the most of the hook's keypoints along the boundary: seen down its
                      # shaft the PCH hides every keypoint but the hook's tip (skills/align.py,
                      # "view_tilt"; oracle seed 90 with a fixed 35 deg lean lost the hook's
                      # track in every round; oracle 85-95: 9 of 11 finish, 6 with the lean,
                      # docs/status.md). The builtin keypoint network is trained on wrist-bent renders
                      # and this tree's task frames (docs/perception-keypoints.md). Without a
                      # keypoint model, the 35 deg lean.
                      params: {arm: psm1, role: dissect, max_rate: 15 deg/s, tolerance: 2 deg,
                               lean: 35 deg, view_tilt: 40 deg}
                # Where the gallbladder is attached, once it is tensioned and before the first
                # energy: the dissection map (skills/dissection_map.py) tells the rounds what
                # is left to cut and `separated` when nothing is. Not before the pull: the
                # pull moves the boundary, points mapped there are never cut over, and the
                # instruments' shafts then lay over them (seed 28: 125 points).
                - timeout:
                    duration: 5 s
                    child:
                      skill: map_boundary
                      name: map_tensioned_boundary
                      params: {frames: 5, max_age: 300 ms}
                - skill: confirm
                  name: checkpoint_before_energy
                  params: {message: "Gallbladder grasped and tensioned, hook aligned. Start dissecting with energy?"}

      - guard:
          name: arms_in_order
          conditions:
            - condition: arm_ready
              params: {arm: psm1}
            - condition: arm_ready
              params: {arm: psm2}
            - condition: in_workspace
              params: {arm: psm1}
            - condition: in_workspace
              params: {arm: psm2}
          child:
            repeat:
              name: dissection_rounds
              # By the dissection map: the free edge still lies beside the liver after the
              # last cut (seed 28: 120-270 boundary points for 100 s), so "no boundary" never
              # came; the map asks whether anything that may be attached is left.
              # And felt free: the view alone was fooled by a neck held out of its sight
              # (builtin 189, 190: "separated" with the firm neck holding).
              until:
                condition: separated
                params: {min_points: 3, frames: 3, dissected: {}, traction_key: traction,
                         confirm_by_feel: true}
              # Passes that find nothing left to cut end at once; the count bounds the looks
              # as well as the rounds (seed 46 was seen separated at pass 15 of 15; seed 83,
              # separated in the twin, had 2 of its 3 confirming looks when pass 25 of 25 ended).
              # The run's max_duration and the energy caps bound the rest.
              max_repetitions: 40
              child:
                selector:
                  name: round_or_observe
                  memory: true           # a failed round is not restarted by the selector
                  children:
                    - sequence:
                        name: round_while_attached
                        children:
                          # something left to cut: boundary that may still be attached.
                          # 3 points, not 5: the last attachment can show as a stump of 3
                          # (oracle seed 95: the firm neck, 40 passes without a round, 0.91).
                          # DESIGN §8.2's 5 boundary points still guard the energy (the
                          # Scene's boundary, freed edge included), and `separated` uses the
                          # same 3, so a stump a round would cut is never called separated.
                          - condition: attached_boundary
                            name: attached_boundary_left
                            params: {min_points: 3, max_age: 300 ms}
                          # A grasp that slipped or tore during a round leaves the forceps
                          # closed on nothing, and every re-tension after it fails at once
                          # (twin seed 12): clear the hook, open and lift the empty jaws, and
                          # grasp and pull again from a fresh look.
                          - selector:
                              name: grasp_held
                              memory: true
                              children:
                                - condition: holding
                                  params: {arm: psm2}
                                - sequence:
                                    name: regrasp
                                    children:
                                      - timeout:
                                          duration: 10 s
                                          child:
                                            skill: retract
                                            name: clear_hook
                                            params: {arm: psm1, distance: 5 mm, along: "-z", speed: 5 mm/s}
                                      - timeout:
                                          duration: 5 s
                                          child:
                                            skill: release
                                            name: open_empty_jaws
                                            params: {arm: psm2, open_angle: 60 deg}
                                      - timeout:
                                          duration: 10 s
                                          child:
                                            skill: retract
                                            name: lift_empty_forceps
                                            # shortened at the workspace: failed approaches that never went down
                                            # lifted it 10 mm each, to the near plane (builtin seed 198)
                                            params: {arm: psm2, distance: 10 mm, along: "+x", speed: 5 mm/s,
                                                     min_distance: 2 mm}
                                      - timeout:
                                          duration: 3 s
                                          child:
                                            skill: wait_for_scene
                                            name: view_for_regrasp
                                            params: {max_age: 300 ms, min_points: 5, new: true}
                                      - subtree: grasp_and_pull
                                      # the new grasp and pull may show stretches the old
                                      # grasp hid: add them to the map
                                      - timeout:
                                          duration: 5 s
                                          child:
                                            skill: map_boundary
                                            name: map_after_regrasp
                                            params: {frames: 5, max_age: 300 ms}
                          # What is left to cut lies beside the forceps: the grasp point is
                          # across the boundary's middle, and the last attachments are often
                          # there. The round's start keeps 8 mm from the forceps (the energy
                          # interlock's 5 mm, dissect_round.yaml), so no round can start, and
                          # pass after pass backed the hook off until it left the workspace
                          # (the fossa twin, oracle seeds 2003 and 2004: 39 passes without a
                          # start). Let go and grasp the sac where its skeleton lies farthest
                          # from what is left, pull it again and map what the new grasp shows.
                          - selector:
                              name: start_clear_of_forceps
                              memory: true
                              children:
                                - condition: attached_boundary
                                  name: attached_clear_of_forceps
                                  params: {min_points: 3, max_age: 300 ms, clear_of: psm2,
                                           clearance: 8 mm}
                                - sequence:
                                    name: regrasp_away
                                    children:
                                      # before letting go: a sac with nothing far enough
                                      # from what is left is not released for nothing
                                      - condition: grasp_away_clear
                                        name: far_end_to_grasp
                                        params: {dissected: {}, end_margin: $away_margin,
                                                 min_away: $away_min, max_age: 300 ms}
                                      - timeout:
                                          duration: 10 s
                                          child:
                                            skill: retract
                                            name: clear_hook_for_regrasp
                                            params: {arm: psm1, distance: 5 mm, along: "-z", speed: 5 mm/s,
                                                     min_distance: 1 mm}
                                      - timeout:
                                          duration: 5 s
                                          child:
                                            skill: release
                                            name: let_go_beside_what_is_left
                                            params: {arm: psm2, open_angle: 60 deg}
                                      - timeout:
                                          duration: 10 s
                                          child:
                                            skill: retract
                                            name: lift_forceps_off
                                            params: {arm: psm2, distance: 10 mm, along: "+x", speed: 5 mm/s,
                                                     min_distance: 2 mm}
                                      - timeout:
                                          duration: 3 s
                                          child:
                                            skill: wait_for_scene
                                            name: view_for_regrasp_away
                                            params: {max_age: 300 ms, min_points: 0, new: true}
                                      - timeout:
                                          duration: 20 s
                                          child:
                                            skill: align
                                            name: align_forceps_again
                                            params: {arm: psm2, role: grasp, max_rate: 15 deg/s,
                                                     tolerance: 2 deg}
                                      # as grasp_and_pull.yaml's approach, to the far end
                                      - timeout:
                                          duration: 30 s
                                          child:
                                            skill: approach
                                            name: approach_far_from_what_is_left
                                            params:
                                              arm: psm2
                                              target: grasp_away
                                              dissected: {}
                                              end_margin: $away_margin
                                              min_away: $away_min
                                              target_mode: latch
                                              along: "-x"
                                              offset: 0 mm
                                              deeper_per_miss: 1 mm
                                              max_deeper: 2 mm
                                              speed: 5 mm/s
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
                                            name: grasp_far_end
                                            params: {arm: psm2, open_angle: 60 deg, close_angle: 0 deg,
                                                     settle: 0.5 s}
                                      # As grasp_and_pull.yaml's pull, accepting a bowed
                                      # boundary at the best pull: what is left is short.
                                      - selector:
                                          name: tension_from_far_end
                                          memory: true
                                          children:
                                            - timeout:
                                                duration: 60 s
                                                child:
                                                  skill: pull_until_linear
                                                  name: pull_from_far_end
                                                  params: {arm: psm2, along: "-z", max_deviation: 0.5 mm,
                                                           step: 1 mm, max_total: 20 mm, settle_frames: 3,
                                                           outlier: 6 mm, outlier_jump: 1.5 mm,
                                                           accept_deviation: 1 mm, overshoot: 0.3 mm,
                                                           overshoot_steps: 2, plateau_steps: 3,
                                                           plateau_gain: 0.05 mm, tear_margin: 2 mm}
                                            - sequence:
                                                name: accept_bowed_from_far_end
                                                children:
                                                  - condition: holding
                                                    params: {arm: psm2}
                                                  - condition: boundary_linear
                                                    params: {max_deviation: 2.5 mm}
                                      - timeout:
                                          duration: 5 s
                                          child:
                                            skill: map_boundary
                                            name: map_after_regrasp_away
                                            params: {frames: 5, max_age: 300 ms}
                          - subtree: dissect_round
                    # Nothing left to cut (the last attachments were cut, possibly in the middle
                    # of a round): look at the next Scene; if the map still finds nothing
                    # attached this pass ends, and `until` counts such Scenes. Boundary that
                    # may still be attached means the round failed for real.
                    - sequence:
                        name: observe_separation
                        children:
                          - timeout:
                              duration: 1 s
                              child:
                                skill: wait_for_scene
                                name: next_scene
                                params: {max_age: 300 ms, min_points: 0, new: true}
                          - condition: separated
                            name: boundary_gone
                            params: {min_points: 3, frames: 1, dissected: {},
                                     traction_key: traction, confirm_by_feel: true}
                    # Nothing that may be attached shows, and the view cannot confirm it: the
                    # liver is not seen bare where the boundary was (the sac may lie over it,
                    # freed or held by a strand with slack: builtin seeds 133, 136, 143, 145,
                    # every attachment cut, never called separated), or it is and no feel has
                    # confirmed it (a neck held out of sight: builtin 189, 190). Feel it: tug
                    # the held sac and read the forceps' load (skills/feel_traction.py);
                    # nothing pulling back is separation, where the
                    # map still shows nothing attached. A held verdict is not felt again until
                    # more has been cut (feel_again, tried on held-out 196-205, rescued no run
                    # and tugging a held sac again lost 202 its last attachment). No tug to *look* under the sac (skills/expose_map.py):
                    # a tug moves a freed sac off the map and one held by a slack strand too,
                    # so sight cannot tell them apart (builtin 133 was called separated at 0.91).
                    - sequence:
                        name: feel_separation
                        children:
                          - invert:
                              child:
                                condition: attached_boundary
                                name: nothing_attached_shows
                                params: {min_points: 3, max_age: 300 ms}
                          - condition: holding
                            name: sac_held
                            params: {arm: psm2}
                          # Along the pull, then both ways along the boundary (the aligned
                          # forceps' y is the surface frame's primary axis): the firm neck 40 mm
                          # off pulls back through the slack sac only when the tug goes away
                          # from it (builtin seed 30 at 102 s: felt free along the pull alone,
                          # the neck holding; the view showed it, the rounds went on).
                          # Lifted 6 mm first: the forceps lying on the sac pinned it to the
                          # liver (its wrist 1.0-1.3 N on builtin fossa 183), and a freed sac
                          # stretched between the jaws and the pinch read not free.
                          # A tug held by the load's slope alone is free where the seen sac
                          # came along whole, both edges 0.8 of the tug: more than any held
                          # sac measured (0.75, the twin probe's mid link; the firm neck on
                          # slope alone 0.08-0.43); builtin 212 read 4.4 mN/mm with every
                          # attachment cut, its edges 0.86 and 0.85 (docs/skills.md).
                          - timeout:
                              duration: 120 s
                              child:
                                skill: feel_traction
                                name: feel_for_attachment
                                params: {arm: psm2, then: ["+y", "-y"], lift: 6 mm,
                                         came_along: 0.8}
                          - condition: separated
                            name: felt_free
                            params: {min_points: 3, frames: 1, dissected: {},
                                     traction_key: traction}
                    # The round failed with boundary left (an energy interlock tripped: the
                    # hook strayed more than 2 mm from a boundary that moved as it was cut; the
                    # start could not be reached): energy is already off; back the hook off and
                    # start the next round from a fresh look. max_repetitions bounds the tries.
                    - sequence:
                        name: back_off_for_next_round
                        children:
                          # Only while the hook is within 30 mm of the boundary: a pass that
                          # found nothing to cut and is not seen separated comes here too, and
                          # pass after pass the back-offs added up (builtin seed 30: 23 such
                          # passes lifted the hook 69 mm towards the camera, where its keypoints
                          # were misread and the vision/kinematics monitor faulted the run;
                          # `make run` with 40 passes reached the envelope's edge). Not less:
                          # the back-offs are what moves the hook off mapped points it hides
                          # (with 10 mm, oracle seeds 85-86: the last 25 passes saw one view in
                          # 9 s, 5-391 map points never seen clear).
                          - selector:
                              name: hook_clear_or_back_off
                              children:
                                - invert:
                                    child:
                                      condition: tip_near_boundary
                                      name: hook_near_boundary
                                      params: {arm: psm1, max_distance: 30 mm}
                                # As far as the workspace allows: a refused retract moves nothing.
                                - force_success:
                                    child:
                                      timeout:
                                        duration: 10 s
                                        child:
                                          skill: retract
                                          name: back_off_hook
                                          params: {arm: psm1, distance: 3 mm, along: "-z", speed: 5 mm/s}
                          # Then move the hook's shaft off what is left to cut: a shaft that
                          # lies along the interface hides it whatever the back-off (oracle
                          # seed 90: the last five attachments under it, no boundary in view,
                          # no round could start, 36 passes on one view in 10 s).
                          - force_success:
                              child:
                                timeout:
                                  duration: 10 s
                                  child:
                                    skill: clear_view
                                    name: hook_off_the_map
                                    params: {arm: psm1, forceps_arm: psm2, speed: 10 mm/s}
                          - timeout:
                              duration: 3 s
                              child:
                                skill: wait_for_scene
                                name: look_again
                                params: {max_age: 300 ms, min_points: 0, new: true}

      # Up to 10 mm each, as far as the workspace admits (at least 2 mm): after a dissection
      # the forceps can stand within 10 mm of the envelope's near plane (seed 134: separated,
      # then the lift refused 0.8 mm short of it, and the run failed).
      - parallel:
          name: retract_both_arms
          policy: all
          children:
            - timeout:
                duration: 10 s
                child:
                  skill: retract
                  name: retract_hook
                  params: {arm: psm1, distance: 10 mm, along: "-z", speed: 10 mm/s,
                           min_distance: 2 mm}
            - timeout:
                duration: 10 s
                child:
                  skill: retract
                  name: lift_gallbladder
                  params: {arm: psm2, distance: 10 mm, along: "+x", speed: 5 mm/s,
                           min_distance: 2 mm}
