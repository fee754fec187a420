name: all_kinds
version: "1.2"
root:
  selector:
    name: top
    children:
      - fallback:
          children:
            - condition: boundary_linear
              params: {max_deviation: 1 mm}
            - invert:
                child:
                  condition: scene_fresh
      - retry:
          attempts: 3
          backoff: 500 ms
          recovery:
            timeout:
              duration: 5 s
              child:
                skill: retract
                params: {arm: psm2, distance: 5 mm}
          child:
            timeout:
              duration: 1 min
              child:
                skill: grasp
                confirm: close the jaws on the gallbladder?
                params: {arm: psm2, jaw_angle: -10 deg}
      - repeat:
          until: {condition: boundary_linear, params: {max_deviation: 2 mm}}
          max_repetitions: 5
          child:
            force_success:
              child:
                skill: hold
      - repeat:
          count: 2
          child:
            force_failure:
              child:
                parallel:
                  policy: n
                  n: 2
                  children:
                    - skill: hold
                      name: first
                    - skill: hold
                      params: {label: $$literal}
      - sequence:
          memory: false
          children:
            - skill: hold
