name: name_beside_kind
version: 1
root:
  sequence:
    children:
      - skill: hold
  name: main
