name: bad_indentation
version: 1
root:
  sequence:
    children:
      - skill: hold
     - skill: hold
