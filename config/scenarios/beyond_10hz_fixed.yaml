# Issue 10, beyond the thesis. Rate-dependent plant (Bouc-Wen A follows the input rate, fitted to
# Table 15's hysteresis column; docs/beyond_thesis_plant.md), 0-15 um sine at the flapper (Table
# 16's reference), 5 cycles at 10 Hz, the thesis's own setup: voltage amplifier, PI + the fixed
# Table 12 Bouc-Wen feedforward (Fig. 41). The check is what the thesis measured with this setup
# (Table 16 test 6) and Table 5.
name: beyond_10hz_fixed
reproduces: Issue 10; Table 16 reference at 10 Hz, thesis setup
description: 'Issue 10, beyond the thesis. Rate-dependent plant (Bouc-Wen A follows the input rate, fitted
  to Table 15''s hysteresis column; docs/beyond_thesis_plant.md), 0-15 um sine at the flapper (Table
  16''s reference), 5 cycles at 10 Hz, the thesis''s own setup: voltage amplifier, PI + the fixed Table
  12 Bouc-Wen feedforward (Fig. 41). The check is what the thesis measured with this setup (Table 16
  test 6) and Table 5.'
differences: >-
  issue 10's claim, not a thesis figure: the adaptive compensator is judged at the
  strain gauge (<= 1 %), the laser against Table 5, the play after the gauge being
  beyond any loop closed on it (docs/campaign.md)
thesis:
  hysteresis_percent: 2.0
profiles: [tuned]
# The bare APA's identified model (compensator and tuned gains): this rate-dependent plant has
# the bare APA's stack (docs/beyond_thesis_plant.md), and issue 10's fixed setup is the thesis's.
tuned_model: bare_apa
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
  plant_simulator:
    rate_dependent: true
analysis:
  kind: cycles
  # Also read the strain gauge, the signal the loop and the compensator act on.
  gauge: true
checks:
- metric: hysteresis_gauge_percent
  max: 2.0
  source: Table 16 test 6 (PI + compensator), on the strain gauge the loop closes on
    (the laser adds the flapper's play; docs/campaign.md)
- metric: hysteresis_percent
  max: 3.0
  source: Table 5
