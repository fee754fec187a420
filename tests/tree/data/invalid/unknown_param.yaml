name: unknown_param
version: 1
root:
  timeout:
    duration: 5 s
    child:
      skill: approach
      params:
        arm: psm2
        sped: 5 mm/s
