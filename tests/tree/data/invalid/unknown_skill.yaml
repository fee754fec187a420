name: unknown_skill
version: 1
root:
  timeout:
    duration: 5 s
    child:
      skill: aproach
      params: {arm: psm2}
