# The same subtree under an energy guard (clean) and not (a warning in the included file).
name: through_subtrees
version: 1
include:
  round: energy_round.yaml
root:
  sequence:
    children:
      - guard:
          energy: true
          conditions: [scene_fresh]
          child:
            subtree: round
      - guard:
          conditions: [scene_fresh]
          child:
            subtree: round
