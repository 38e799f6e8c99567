# Table 16 test 1, Fig. 63
# Closed loop, 0-15 um sine at the flapper, 5 cycles at 0.05 Hz, PI alone, voltage amplifier. The
# thesis measured 1.3 % hysteresis (inner cycles averaged, Section 4.3); ours must be at or below
# it. At 0.05 Hz the run is 100 s long: it runs at 1 kHz (tuned profile: tune's 1 kHz gains,
# scenario.TUNED_GAINS; still a loop far faster than 0.05 Hz).
name: table16_0p05hz_pi
reproduces: Table 16 test 1, Fig. 63
description: 'Closed loop, 0-15 um sine at the flapper, 5 cycles at 0.05 Hz, PI alone, voltage amplifier.
  The thesis measured 1.3 % hysteresis (inner cycles averaged, Section 4.3); ours must be at or below
  it. At 0.05 Hz the run is 100 s long: it runs at 1 kHz (tuned profile: tune''s 1 kHz gains, scenario.TUNED_GAINS;
  still a loop far faster than 0.05 Hz).'
differences: >-
  the flapper's play after the strain gauge, worn by the loop's jitter, is the floor
  at 0.05 Hz
thesis:
  hysteresis_percent: 1.3
profiles: [thesis, tuned]
control_rate_hz: 1000.0
quick: false
nodes:
  reference_generator:
    kind: sine
    unit: m
    amplitude: 7.5e-06
    offset: 7.5e-06
    frequency_hz: 0.05
    cycles: 5
  pi_controller:
    mode: pi
analysis:
  kind: cycles
checks:
- metric: hysteresis_percent
  profile: tuned
  max: 1.3
  source: Table 16 test 1
- metric: hysteresis_percent
  profile: tuned
  max: 3.0
  source: Table 5
