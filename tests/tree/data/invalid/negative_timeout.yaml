name: negative_timeout
version: 1
root:
  timeout:
    duration: -2 s
    child:
      skill: hold
