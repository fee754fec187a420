name: unsafe
version: 1
root:
  sequence:
    children:
      - skill: energize
      - skill: approach
        params: {arm: psm2}
      - retry:
          attempts: 3
          child:
            timeout:
              duration: 5 s
              child:
                skill: grasp
                params: {arm: psm2}
