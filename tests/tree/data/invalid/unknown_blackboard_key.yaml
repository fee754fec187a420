name: unknown_blackboard_key
version: 1
blackboard:
  grasp_offset: 3 mm
root:
  timeout:
    duration: 5 s
    child:
      skill: approach
      params: {arm: psm2, offset: $grasp_ofset}
