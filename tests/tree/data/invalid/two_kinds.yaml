name: two_kinds
version: 1
root:
  sequence:
    children:
      - skill: hold
        condition: scene_fresh
