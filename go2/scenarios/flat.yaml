name: flat
description: Stand on flat ground for 10 s (smoke test of the whole stack)
seed: 0
duration_s: 10
start: stand
terrain:
  kind: flat
  friction: 0.8
