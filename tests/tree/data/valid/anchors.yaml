# Anchors and merge keys are plain YAML; the loader keeps them working.
name: anchors
version: 1
root:
  sequence:
    children:
      - timeout:
          duration: 5 s
          child:
            skill: approach
            params: &approach_params
              arm: psm2
              offset: 1 mm
      - timeout:
          duration: 5 s
          child:
            skill: approach
            params:
              <<: *approach_params
              offset: 2 mm
