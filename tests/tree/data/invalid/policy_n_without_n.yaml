name: policy_n_without_n
version: 1
root:
  parallel:
    policy: n
    children:
      - skill: hold
      - skill: hold
