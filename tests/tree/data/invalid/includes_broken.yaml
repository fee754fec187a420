name: includes_broken
version: 1
include:
  broken: unknown_skill.yaml
root:
  subtree: broken
