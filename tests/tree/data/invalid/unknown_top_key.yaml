name: unknown_top_key
version: 1
blackbaord:
  offset: 1 mm
root:
  skill: hold
