name: misspelt_policy
version: 1
root:
  parallel:
    policy: al
    children:
      - skill: hold
