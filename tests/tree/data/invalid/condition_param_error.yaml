name: condition_param_error
version: 1
root:
  guard:
    conditions:
      - condition: arm_ready
        params: {arm: psm3}
    child:
      skill: hold
