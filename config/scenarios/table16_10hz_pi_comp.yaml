# Table 16 test 6, Fig. 65
# Closed loop, 0-15 um sine at the flapper, 5 cycles at 10 Hz, PI with the Bouc-Wen feedforward
# (Fig. 41), voltage amplifier. The thesis measured 2.0 % hysteresis (inner cycles averaged,
# Section 4.3); ours must be at or below it.
name: table16_10hz_pi_comp
reproduces: Table 16 test 6, Fig. 65
description: Closed loop, 0-15 um sine at the flapper, 5 cycles at 10 Hz, PI with the Bouc-Wen feedforward
  (Fig. 41), voltage amplifier. The thesis measured 2.0 % hysteresis (inner cycles averaged, Section
  4.3); ours must be at or below it.
differences: >-
  thesis profile: the bare-APA compensator's residual on the mounted stack plus the
  play; tuned: the assembly's identified compensator leaves 0.38 % at the gauge, the
  rest is the play (1.07 %)
thesis:
  hysteresis_percent: 2.0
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
    mode: pi_feedforward
analysis:
  kind: cycles
checks:
- metric: hysteresis_percent
  profile: tuned
  max: 2.0
  source: Table 16 test 6
- metric: hysteresis_percent
  profile: tuned
  max: 3.0
  source: Table 5
