name: safe
version: 1
root:
  sequence:
    children:
      - guard:
          energy: true
          conditions: [scene_fresh]
          child:
            skill: energize
      - timeout:
          duration: 5 s
          child:
            skill: approach
            params: {arm: psm2}
      - retry:
          attempts: 3
          recovery:
            timeout:
              duration: 5 s
              child:
                skill: retract
                params: {arm: psm2}
          child:
            timeout:
              duration: 5 s
              child:
                skill: grasp
                params: {arm: psm2}
      - guard:
          conditions: [scene_fresh]
          child:
            skill: hold
