# Table 16 test 4, Fig. 64
# Closed loop, 0-15 um sine at the flapper, 5 cycles at 1 Hz, PI with the Bouc-Wen feedforward
# (Fig. 41), voltage amplifier. The thesis measured 1.5 % hysteresis (inner cycles averaged,
# Section 4.3); ours must be at or below it. Run at 5 kHz, where the default gains still meet
# Table 7 (docs/model.md).
name: table16_1hz_pi_comp
reproduces: Table 16 test 4, Fig. 64
description: Closed loop, 0-15 um sine at the flapper, 5 cycles at 1 Hz, PI with the Bouc-Wen feedforward
  (Fig. 41), voltage amplifier. The thesis measured 1.5 % hysteresis (inner cycles averaged, Section
  4.3); ours must be at or below it. Run at 5 kHz, where the default gains still meet Table 7 (docs/model.md).
differences: >-
  the compensator takes part of the stack loop, the play remains
thesis:
  hysteresis_percent: 1.5
profiles: [thesis, tuned]
control_rate_hz: 5000.0
quick: false
nodes:
  reference_generator:
    kind: sine
    unit: m
    amplitude: 7.5e-06
    offset: 7.5e-06
    frequency_hz: 1.0
    cycles: 5
  pi_controller:
    mode: pi_feedforward
analysis:
  kind: cycles
checks:
- metric: hysteresis_percent
  profile: tuned
  max: 1.5
  source: Table 16 test 4
- metric: hysteresis_percent
  profile: tuned
  max: 3.0
  source: Table 5
