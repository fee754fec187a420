name: wrong_dimension
version: 1
root:
  timeout:
    duration: 5 s
    child:
      skill: approach
      params:
        arm: psm2
        offset: 2 s
