# Section 3.4.5 / Table 12: the identification run the thesis profile's compensator comes from
# The bare APA (flapper not mounted: no flapper load, the laser on the APA tip) driven open loop
# with a 0-150 V triangle at 1 Hz, the test Table 12 was fitted on. The campaign runs it first and
# fits the compensator's Bouc-Wen set to its bag with `identify` (stroke gain 1: the laser sees
# the free stroke); the compensator of every thesis-profile run (and of the tuned runs whose
# tuned_model is bare_apa) gets that set, never the plant's own parameters (issue 18); the tuned
# profile's default model comes from identification_assembly_1hz. As a Table 15 point (the bare
# APA at 1 Hz) its hysteresis must lie in Table 15's band.
name: identification_bare_apa_1hz
reproduces: Section 3.4.5 / Table 12 identification run (bare APA, 1 Hz triangle)
description: 'The bare APA (flapper not mounted) driven open loop with a 0-150 V triangle at 1 Hz,
  the test Table 12 was fitted on. The campaign fits the thesis profile''s compensator to this
  bag with identify (stroke gain 1), so no compensator holds the plant''s own parameters.'
differences: >-
  the bare APA of Table 12 (the thesis measured 13.84 % on it, Table 15's 1 Hz
  triangle); the fit becomes the thesis profile's compensator
thesis:
  hysteresis_percent: 13.84
identifies: true
identified_model: bare_apa
control_rate_hz: 1000.0
quick: true
nodes:
  reference_generator:
    kind: triangle
    unit: V
    amplitude: 75.0
    offset: 75.0
    frequency_hz: 1.0
    cycles: 3
  pi_controller:
    mode: open_loop
  plant_simulator:
    flapper_mounted: false
  hysteresis_analyzer:
    input_signal: piezo_voltage
    hysteresis_limit_percent: 100.0
    stroke_limit_m: 0.001
analysis:
  kind: cycles
checks:
- metric: hysteresis_percent
  min: 10.26
  source: Table 15 band, low end
- metric: hysteresis_percent
  max: 14.97
  source: Table 15 band, high end
