name: unknown_subtree
version: 1
include:
  dissect_round: ../valid/dissect_round.yaml
root:
  sequence:
    children:
      - subtree: disect_round
