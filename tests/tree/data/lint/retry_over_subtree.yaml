name: retry_over_subtree
version: 1
include:
  round: energy_round.yaml
root:
  guard:
    energy: true
    conditions: [scene_fresh]
    child:
      retry:
        attempts: 2
        child:
          subtree: round
