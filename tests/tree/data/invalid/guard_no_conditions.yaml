name: guard_no_conditions
version: 1
root:
  guard:
    conditions: []
    child:
      skill: hold
