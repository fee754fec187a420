name: many_errors
version: 1
blackboard:
  offset: 1 mm
root:
  sequence:
    children:
      - skill: aproach
        params: {arm: psm2}
      - timeout:
          duration: 5 s
          child:
            skill: approach
            params: {arm: psm2, offset: $ofset, speed: 5 s}
      - parallel:
          policy: everyone
          children: [{skill: hold}]
      - retry:
          attempts: 0
          child: {skill: hold}
      - guard:
          conditions: [scene_frsh]
          child: {skill: hold}
