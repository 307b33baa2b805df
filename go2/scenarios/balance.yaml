# Stand, then for each pair in turn: settle 4 s, shift the CoM onto the support diagonal (2 s),
# lift the other pair 8 cm (~1 s), hold 20 s on two legs, lower (~1 s).
# duration: 2 s stand-up + 2 x (4 + 2 + 2 + 20) + 4 s = 62 s.
name: balance
description: Two-leg balance on flat ground, each diagonal in turn (rflh, then lfrh) held 20 s
seed: 0
duration_s: 62
start: stand
terrain:
  kind: flat
  friction: 0.8
gait:
  settle_s: 4.0
  hold_s: 20.0
  lift_height_m: 0.08
  pairs: [rflh, lfrh]
