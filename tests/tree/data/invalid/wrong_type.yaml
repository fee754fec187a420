name: wrong_type
version: 1
root:
  retry:
    attempts: three
    child:
      skill: hold
