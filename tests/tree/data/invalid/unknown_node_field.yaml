name: unknown_node_field
version: 1
root:
  skill: hold
  parms: {label: x}
