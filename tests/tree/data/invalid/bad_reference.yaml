name: bad_reference
version: 1
root:
  skill: hold
  params: {label: $not a key}
