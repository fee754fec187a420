name: unknown_kind
version: 1
root:
  sequnce:
    children:
      - skill: hold
