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
  grasp_depth: 1 mm          # how far past the Scene's grasp point the jaws go, along -x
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
                          params: {arm: psm2, distance: 5 mm, along: "+x", speed: 5 mm/s}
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
                    - timeout:
                        duration: 20 s
                        child:
                          skill: approach
                          name: approach_grasp_point
                          params:
                            arm: psm2
                            target: grasp_point
                            along: "-x"
                            offset: $grasp_depth
                            speed: $approach_speed
                            tolerance: 0.5 mm
                    - timeout:
                        duration: 5 s
                        child:
                          skill: grasp
                          name: grasp_gallbladder
                          params: {arm: psm2, open_angle: 60 deg, close_angle: 0 deg, settle: 0.5 s}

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
                  max_total: 15 mm
                  settle_frames: 3
                  outlier: 3 mm
