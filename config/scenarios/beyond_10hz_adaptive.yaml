# Issue 10, beyond the thesis. Rate-dependent plant (Bouc-Wen A follows the input rate, fitted to
# Table 15's hysteresis column; docs/beyond_thesis_plant.md), 0-15 um sine at the flapper (Table
# 16's reference), 5 cycles at 10 Hz, PI + the adaptive compensator (RLS re-identification of A,
# B, C from the strain gauge, seeded with Table 12; core/adaptive.py; inverting the reference one control period ahead), voltage amplifier. Issue
# 10's claim: below 1 % hysteresis.
name: beyond_10hz_adaptive
reproduces: Issue 10; Table 16 reference at 10 Hz, adaptive
description: 'Issue 10, beyond the thesis. Rate-dependent plant (Bouc-Wen A follows the input rate, fitted
  to Table 15''s hysteresis column; docs/beyond_thesis_plant.md), 0-15 um sine at the flapper (Table
  16''s reference), 5 cycles at 10 Hz, PI + the adaptive compensator (RLS re-identification of A, B,
  C from the strain gauge, seeded with Table 12; core/adaptive.py; inverting the reference one control period ahead), voltage amplifier. Issue 10''s claim:
  below 1 % hysteresis.'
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
  bouc_wen_compensator:
    adaptive: true
    # Invert the reference one control period ahead: the drive is held over one period
    # (ReferencePreview, core/compensator.py).
    lead_periods: 1.0
analysis:
  kind: cycles
  # Also read the strain gauge, the signal the loop and the compensator act on.
  gauge: true
checks:
- metric: hysteresis_gauge_percent
  max: 1.0
  source: 'issue 10: below 1 % at every frequency, on the strain gauge the compensator learns
    from (the play between gauge and nozzle is beyond its reach; docs/campaign.md)'
- metric: hysteresis_percent
  max: 3.0
  source: Table 5
- metric: estimate_count
  min: 1
  source: the adaptive compensator published estimates
