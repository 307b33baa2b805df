# Default of `ultraslow run`: the diagonal gait along a straight course of pegs in +x.
# Course timing (go2.scenario): stand-up 2 s, then per step a four-leg settle (gait.settle_s)
# and a ~10 s two-leg phase (shift 2 s, lift/lower 2 s, hold gait.hold_s = 6 s), so
# T_step = 14 s and duration_s = 2 + 12 * 14 + 4 ~ 175 s.
name: pegs
description: Diagonal gait along a 12-step peg course in +x; each peg rises shortly before it is needed
seed: 0
duration_s: 175
start: stand                # stand | lying
terrain:
  kind: pegs                # flat | pegs
  friction: 0.8             # sliding friction of the ground and pegs
  patches: []               # [{x: [x0, x1], y: [y0, y1], friction: 0.3}] slippery areas
pegs:
  layout: course            # course (generated from the fields below) | list
  steps: 12                 # diagonal steps along the course
  step_length_m: 0.10       # forward advance per step
  radius_m: 0.04
  height_m: 0.0             # top of each peg above the ground
  jitter_m: 0.01            # random offset of each peg (seeded)
  appear: sequential        # all | sequential (a peg rises only shortly before it is needed)
  appear_delay_s: [0.5, 3.0]
  list: []                  # [{x, y, z, radius, t_appear}] when layout is list
pushes: []                  # [{t_s, force_n: [fx, fy, fz], duration_s}] on the base
payload_kg: 0.0             # extra mass fixed to the base, unknown to the controller
payload_pos_m: [0, 0, 0.08] # where it sits, base frame
sensor_noise: default       # none | default
faults:
  drop_rate: 0.0            # probability a frame is dropped
  corrupt_rate: 0.0         # probability a frame is corrupted
  latency_ms: 0.0
  jitter_ms: 0.0
  outage_ms: 0.0
  outage_at_s: null
gait:
  settle_s: 4.0             # four-leg settle before each lift
  hold_s: 6.0               # two-leg hold of a course step
  lift_height_m: 0.08
  pairs: [rflh, lfrh]       # support pairs in turn (the course alternates rflh, lfrh)
