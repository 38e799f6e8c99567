# Fig. 61 / Fig. 62 (PI on the ramp)
# The ramp of Fig. 59 in flapper metres with the PI controller on the strain gauge. The thesis
# computed (9.823 - 9.593)/19 = 1.2 % hysteresis. Run at 2 kHz (a 20 s ramp needs no kHz bandwidth),
# tuned profile with tune's 2 kHz gains (scenario.TUNED_GAINS).
name: fig61_ramp_pi
reproduces: Fig. 61 / Fig. 62 (PI on the ramp)
description: The ramp of Fig. 59 in flapper metres with the PI controller on the strain gauge. The
  thesis computed (9.823 - 9.593)/19 = 1.2 % hysteresis. Run at 2 kHz (a 20 s ramp needs no kHz
  bandwidth), tuned profile with tune's 2 kHz gains (scenario.TUNED_GAINS).
differences: >-
  the flapper's play (2 x 0.08 um, 0.97 % of 16.5 um) after the strain gauge, worn by
  the loop's noise-driven jitter; the thesis reading misses its band (0.8-1.8 %)
thesis:
  hysteresis_percent: 1.2
profiles: [thesis, tuned]
control_rate_hz: 2000.0
nodes:
  reference_generator:
    kind: ramp
    unit: m
    high: 1.6518398814403475e-05
    low: 0.0
    leg_s: 10.0
    cycles: 3
  pi_controller:
    mode: pi
analysis:
  kind: cycles
checks:
- metric: hysteresis_percent
  profile: tuned
  max: 1.2
  source: Fig. 61
