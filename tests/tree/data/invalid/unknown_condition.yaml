name: unknown_condition
version: 1
root:
  guard:
    conditions:
      - scene_fresh
      - arm_redy
    child:
      skill: hold
