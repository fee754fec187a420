name: blackboard_wrong_type
version: 1
blackboard:
  grasp_offset: 3 s
root:
  timeout:
    duration: 5 s
    child:
      skill: approach
      params: {arm: psm2, offset: $grasp_offset}
