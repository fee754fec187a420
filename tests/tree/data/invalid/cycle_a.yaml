name: cycle_a
version: 1
include:
  b: cycle_b.yaml
root:
  subtree: b
