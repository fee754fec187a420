name: huge_retry
version: 1
root:
  retry:
    attempts: 1000000000000
    child:
      skill: hold
