# The balance schedule; the first two-leg hold (pair rflh) runs from about t = 9 s to 29 s
# (stand-up 2 + settle 4 + shift 2 + lift 1), and a 10 N lateral push hits the base at 15 s.
name: push
description: Two-leg balance schedule with a 10 N lateral push for 0.1 s during the first two-leg hold
seed: 0
duration_s: 62
start: stand
terrain:
  kind: flat
  friction: 0.8
pushes:
  - {t_s: 15.0, force_n: [0.0, 10.0, 0.0], duration_s: 0.1}
gait:
  settle_s: 4.0
  hold_s: 20.0
  lift_height_m: 0.08
  pairs: [rflh, lfrh]
