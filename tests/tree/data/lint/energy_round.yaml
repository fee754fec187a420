name: energy_round
version: 1
root:
  skill: energize
