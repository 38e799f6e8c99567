# Table 16 test 3, Fig. 64
# Closed loop, 0-15 um sine at the flapper, 5 cycles at 1 Hz, PI alone, voltage amplifier. The
# thesis measured 1.7 % hysteresis (inner cycles averaged, Section 4.3); ours must be at or below
# it. Run at 5 kHz, where the default gains still meet Table 7 (docs/model.md).
name: table16_1hz_pi
reproduces: Table 16 test 3, Fig. 64
description: Closed loop, 0-15 um sine at the flapper, 5 cycles at 1 Hz, PI alone, voltage amplifier.
  The thesis measured 1.7 % hysteresis (inner cycles averaged, Section 4.3); ours must be at or below
  it. Run at 5 kHz, where the default gains still meet Table 7 (docs/model.md).
differences: >-
  the play plus the PI's residual of the mounted stack's loop
thesis:
  hysteresis_percent: 1.7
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
    mode: pi
analysis:
  kind: cycles
checks:
- metric: hysteresis_percent
  profile: tuned
  max: 1.7
  source: Table 16 test 3
- metric: hysteresis_percent
  profile: tuned
  max: 3.0
  source: Table 5
