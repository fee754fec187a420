name: bad_blackboard_key
version: 1
blackboard:
  grasp offset: 3 mm
root:
  skill: hold
