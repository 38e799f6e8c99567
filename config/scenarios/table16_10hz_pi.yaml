# Table 16 test 5, Fig. 65
# Closed loop, 0-15 um sine at the flapper, 5 cycles at 10 Hz, PI alone, voltage amplifier. The
# thesis measured 7.0 % hysteresis (inner cycles averaged, Section 4.3); ours must be at or below
# it. PI alone at 10 Hz is not held to Table 5's 3 %: the thesis measured 7 % there itself, the
# loop's phase lag at 10 Hz, which is what the compensator removes.
name: table16_10hz_pi
reproduces: Table 16 test 5, Fig. 65
description: 'Closed loop, 0-15 um sine at the flapper, 5 cycles at 10 Hz, PI alone, voltage amplifier.
  The thesis measured 7.0 % hysteresis (inner cycles averaged, Section 4.3); ours must be at or below
  it. PI alone at 10 Hz is not held to Table 5''s 3 %: the thesis measured 7 % there itself, the
  loop''s phase lag at 10 Hz, which is what the compensator removes.'
differences: >-
  the integral's residual (the loop's lag and the stack loop it leaves); tuned on the
  mounted assembly's identified model, ki 6.64e9 against the thesis's 5e9
thesis:
  hysteresis_percent: 7.0
profiles: [thesis, tuned]
control_rate_hz: 10000.0
quick: true
nodes:
  reference_generator:
    kind: sine
    unit: m
    amplitude: 7.5e-06
    offset: 7.5e-06
    frequency_hz: 10.0
    cycles: 5
  pi_controller:
    mode: pi
analysis:
  kind: cycles
checks:
- metric: hysteresis_percent
  profile: tuned
  max: 7.0
  source: Table 16 test 5
