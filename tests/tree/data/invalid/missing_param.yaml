name: missing_param
version: 1
root:
  timeout:
    duration: 5 s
    child:
      skill: approach
      params: {offset: 1 mm}
