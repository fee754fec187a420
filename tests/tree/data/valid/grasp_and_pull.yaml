# The example of spec.py's docstring, with every kind of reference in use.
name: grasp_and_pull
version: 1
description: Align to the gallbladder, grasp it and pull, then dissect one round.
blackboard:
  grasp_offset: 3 mm
  pull_speed: 2 mm/s
include:
  dissect_round: dissect_round.yaml
root:
  sequence:
    name: main
    children:
      - guard:
          conditions:
            - scene_fresh
            - condition: arm_ready
              params: {arm: psm2}
          child:
            timeout:
              duration: 10 s
              child:
                skill: approach
                name: approach_grasp_point
                params: {arm: psm2, offset: $grasp_offset}
      - timeout:
          duration: 30 s
          child:
            skill: pull_until_linear
            params: {arm: psm2, speed: $pull_speed, max_deviation: 1.5 mm}
      - subtree: dissect_round
