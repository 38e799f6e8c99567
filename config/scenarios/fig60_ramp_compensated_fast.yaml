# Fig. 60 (feedforward compensator)
# The same ramp with the inverse Bouc-Wen feedforward alone: the reference is the ramp's linear
# image in flapper metres (stroke_gain x d x V, 16.5 um at 50 V) and the compensator turns it
# into the drive. The thesis cut the hysteresis from 12.6 % to 5.26 %; the compensator holds the
# bare-APA set identify fitted (issue 18), the plant is the assembly, so it leaves a loop of its
# own, as the thesis's did. Three cycles, the inner one analysed. Fast variant: 1
# s legs instead of 10 s (the model is rate independent at this speed), for the quick campaign.
name: fig60_ramp_compensated_fast
reproduces: Fig. 60 (feedforward compensator)
description: 'The same ramp with the inverse Bouc-Wen feedforward alone: the reference is the ramp''s
  linear image in flapper metres (stroke_gain x d x V, 16.5 um at 50 V) and the compensator turns
  it into the drive. The thesis cut the hysteresis from 12.6 % to 5.26 %; the compensator holds the
  bare-APA set identify fitted (issue 18), the plant is the assembly, so it leaves a loop of its
  own, as the thesis''s did. Three cycles, the inner one analysed. Fast variant: 1
  s legs instead of 10 s (the model is rate independent at this speed), for the quick campaign.'
differences: >-
  as fig60_ramp_compensated, on 1 s legs: the bare-APA compensator under-compensates
  the mounted stack; the play is beyond it
thesis:
  hysteresis_percent: 5.26
control_rate_hz: 1000.0
quick: true
nodes:
  reference_generator:
    kind: ramp
    unit: m
    high: 1.6518398814403475e-05
    low: 0.0
    leg_s: 1.0
    cycles: 3
  pi_controller:
    mode: feedforward
analysis:
  kind: cycles
checks:
- metric: hysteresis_percent
  max: 5.26
  source: Fig. 60
