name: duplicate_key
version: 1
root:
  sequence:
    name: first
    children:
      - skill: hold
    name: second
