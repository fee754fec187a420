name: cycle_b
version: 1
include:
  a: cycle_a.yaml
root:
  subtree: a
