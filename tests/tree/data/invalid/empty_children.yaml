name: empty_children
version: 1
root:
  selector:
    name: nothing_to_select
    children: []
