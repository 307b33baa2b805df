# Flat ground (kind flat: no pegs) of friction 0.8, with 0.3-friction squares of 16 cm under
# the feet of the lfrh diagonal (FL at (0.193, 0.142), RR at (-0.193, -0.142)). The robot
# shifts onto that diagonal and lifts FR and RL, balancing on the two slippery feet; the
# controller is not told about the patches (it takes mu from terrain.friction).
# duration: 2 + (4 + 2 + 2 + 20) + 4 = 34 s, rounded up.
name: slippery
description: Two-leg balance on the lfrh diagonal whose feet stand on friction-0.3 patches
seed: 0
duration_s: 36
start: stand
terrain:
  kind: flat
  friction: 0.8
  patches:
    - {x: [0.113, 0.273], y: [0.062, 0.222], friction: 0.3}     # under FL
    - {x: [-0.273, -0.113], y: [-0.222, -0.062], friction: 0.3}  # under RR
gait:
  settle_s: 4.0
  hold_s: 20.0
  lift_height_m: 0.08
  pairs: [lfrh]
