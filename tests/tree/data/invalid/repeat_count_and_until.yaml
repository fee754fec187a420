name: repeat_count_and_until
version: 1
root:
  repeat:
    count: 3
    until: scene_fresh
    child:
      skill: hold
