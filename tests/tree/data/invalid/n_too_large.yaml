name: n_too_large
version: 1
root:
  parallel:
    policy: n
    n: 3
    children:
      - skill: hold
      - skill: hold
