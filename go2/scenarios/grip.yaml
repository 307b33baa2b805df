# Two legs lose grip: flat ground of friction 0.8 with 0.3-friction squares of 16 cm under the
# feet of the rflh diagonal (FR at (0.193, -0.142), RL at (-0.193, 0.142)). The robot balances
# on the grippy lfrh diagonal and lifts the slippery pair off its patches and back onto them;
# the four-leg settles before and after load the slippery feet (the controller is not told
# about the patches: it takes mu from terrain.friction). Compare `slippery`, where the robot
# balances ON the slippery diagonal.
# duration: 2 + (4 + 2 + 2 + 20) + 4 = 34 s, rounded up.
name: grip
description: Two-leg balance on the grippy lfrh diagonal while the rflh feet, on friction-0.3 patches, lift and land
seed: 0
duration_s: 36
start: stand
terrain:
  kind: flat
  friction: 0.8
  patches:
    - {x: [0.113, 0.273], y: [-0.222, -0.062], friction: 0.3}   # under FR
    - {x: [-0.273, -0.113], y: [0.062, 0.222], friction: 0.3}   # under RL
gait:
  settle_s: 4.0
  hold_s: 20.0
  lift_height_m: 0.08
  pairs: [lfrh]
