version: 1
root:
  skill: hold
