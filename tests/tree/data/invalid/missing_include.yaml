name: missing_include
version: 1
include:
  dissect: no_such_file.yaml
root:
  subtree: dissect
