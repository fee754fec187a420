name: child_is_string
version: 1
root:
  invert:
    child: hold
