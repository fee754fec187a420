name: missing_child
version: 1
root:
  sequence:
    children:
      - skill: hold
      - retry:
          attempts: 2
