# Table 15 (0.1 Hz sine), Fig. 47
# Open loop, a sine of 0-150 V at the piezo at 0.1 Hz, the APA free of load as in the
# characterisation tests of Section 4.2. The thesis fitted one Bouc-Wen set per test and reports
# 12.41 % hysteresis for this one; all of Table 15 lies in 10.26-14.97 %. We run the single Table
# 12 model and expect to land in that band. 3 cycles (the inner one is analysed) keep the slow
# runs short.
name: table15_open_loop_sine_0p1hz
reproduces: Table 15 (0.1 Hz sine), Fig. 47
description: Open loop, a sine of 0-150 V at the piezo at 0.1 Hz, the APA free of load as in the
  characterisation tests of Section 4.2. The thesis fitted one Bouc-Wen set per test and reports
  12.41 % hysteresis for this one; all of Table 15 lies in 10.26-14.97 %. We run the single Table
  12 model and expect to land in that band. 3 cycles (the inner one is analysed) keep the slow runs
  short.
differences: >-
  one Bouc-Wen set (Table 12) at every frequency, so no Table 15 trend: the thesis
  fitted a set per frequency (docs/model.md section 9); model error on one set,
  Section 4.2
thesis:
  hysteresis_percent: 12.41
  # Section 4.2: max |model - measured| per 80 um of full stroke (Figs. 48-56).
  model_error_percent: 1.7
control_rate_hz: 1000.0
seed: 0
quick: false
nodes:
  reference_generator:
    kind: sine
    unit: V
    amplitude: 75.0
    offset: 75.0
    frequency_hz: 0.1
    cycles: 3
  pi_controller:
    mode: open_loop
  plant_simulator:
    # Section 4.2: Table 15 was measured "at free condition", the bare APA.
    flapper_mounted: false
  hysteresis_analyzer:
    input_signal: piezo_voltage
    hysteresis_limit_percent: 100.0
    stroke_limit_m: 0.001
analysis:
  kind: cycles
  # The compensator's model against this run (Section 4.2, Figs. 47-56).
  model_error: true
checks:
- metric: hysteresis_percent
  min: 10.26
  source: Table 15 band, low end
- metric: hysteresis_percent
  max: 14.97
  source: Table 15 band, high end
- metric: model_error_percent
  max: 3.0
  source: 'Section 4.2: model and experiment differ by up to about 3 % of the 80 um stroke'
