name: missing_root
version: 1
