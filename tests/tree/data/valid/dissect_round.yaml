name: dissect_round
version: 1
blackboard:
  burst: 500 ms
root:
  guard:
    name: energy_interlock
    energy: true
    conditions:
      - condition: scene_fresh
        params: {max_age: 300 ms}
    child:
      timeout:
        duration: 20 s
        child:
          parallel:
            policy: one
            children:
              - skill: follow_boundary
                params: {arm: psm1, speed: 5 mm/s}
              - skill: energize
                params: {duration: $burst}
