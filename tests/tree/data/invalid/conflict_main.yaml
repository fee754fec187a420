name: conflict_main
version: 1
blackboard:
  burst: 200 ms
include:
  dissect_round: ../valid/dissect_round.yaml
root:
  subtree: dissect_round
