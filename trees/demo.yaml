# A demonstration of the tree language on the fake devices of executive.testing:
# readiness guard, timeouts, a retry with a recovery branch, a supervised checkpoint, and an
# energy guard under which energy is requested while an arm moves.
#
# It is what `make run` runs until the digital twin's dissection tree takes its place.
#   surgex run trees/demo.yaml --config config/demo.yaml --autonomy full --out runs/demo
name: demo
version: 1
description: Move both arms, pass a checkpoint, energize briefly while moving, retract.

blackboard:
  travel_speed: 10 mm/s
  cut_speed: 2 mm/s

root:
  sequence:
    name: demo
    children:
      - guard:
          name: arms_ready
          conditions:
            - condition: arm_ready
              params: {arm: psm1}
            - condition: arm_ready
              params: {arm: psm2}
          child:
            parallel:
              name: position_both_arms
              policy: all
              children:
                - timeout:
                    duration: 10 s
                    child:
                      skill: move_to
                      name: position_forceps
                      params: {arm: psm2, target: [-15 mm, 0 mm, 100 mm], speed: $travel_speed}
                - retry:
                    attempts: 2
                    recovery:
                      skill: wait
                      params: {duration: 0.5 s}
                    child:
                      timeout:
                        duration: 10 s
                        child:
                          skill: move_to
                          name: position_hook
                          params: {arm: psm1, target: [10 mm, -5 mm, 98 mm], speed: $travel_speed}

      - skill: confirm
        name: checkpoint_before_energy
        params: {message: "Arms in position. Deliver energy along a 5 mm line?"}

      - guard:
          name: energy_zone
          energy: true
          conditions:
            - condition: arm_ready
              params: {arm: psm1}
            - condition: scene_fresh
              params: {max_age: 300 ms, min_boundary_points: 5}
          child:
            parallel:
              name: cut_line
              policy: one
              children:
                - timeout:
                    duration: 8 s
                    child:
                      skill: move_to
                      name: hook_along_line
                      params: {arm: psm1, target: [10 mm, 0 mm, 98 mm], speed: $cut_speed}
                - skill: energize
                  params: {mode: cut, max_on: 0.8 s}

      - timeout:
          duration: 10 s
          child:
            skill: move_to
            name: retract_hook
            params: {arm: psm1, target: [20 mm, -10 mm, 90 mm], speed: $travel_speed}
