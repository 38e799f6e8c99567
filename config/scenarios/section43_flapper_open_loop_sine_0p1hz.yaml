# Section 4.3 (flapper open-loop sine, 0.1 Hz)
# Section 4.3's open-loop position test on the flapper mechanism: a sine at the piezo, here 0-50 V
# (Fig. 59's 2.5 V at the amplifier input, gain 20), at 0.1 Hz, no compensator, no loop. The thesis
# ran 0.1-10 Hz and gives no figure, only that the stroke stays within the allowed one; this run
# checks that (Table 5, +-15 um) and reports the hysteresis on the laser and on the gauge
# (the mounted assembly: docs/model.md section 9).
name: section43_flapper_open_loop_sine_0p1hz
reproduces: Section 4.3 (flapper open-loop sine, 0.1 Hz)
description: "Section 4.3's open-loop position test on the flapper mechanism: a sine at the piezo,
  here 0-50 V (Fig. 59's 2.5 V at the amplifier input, gain 20), at 0.1 Hz, no compensator, no
  loop. The thesis ran 0.1-10 Hz and gives no figure, only that the stroke stays within the allowed
  one; this run checks that (Table 5, +-15 um) and reports the hysteresis on the laser and on
  the gauge (the mounted assembly: docs/model.md section 9)."
differences: >-
  no thesis figure; the stroke stays within Table 5's +-15 um on the mounted stack
thesis:
  # No measured figure: only that the stroke stays within the allowed one (Table 5: +-15 um).
  peak_to_peak_m: 3.0e-05
control_rate_hz: 1000.0
seed: 0
quick: false
nodes:
  reference_generator:
    kind: sine
    unit: V
    amplitude: 25.0
    offset: 25.0
    frequency_hz: 0.1
    cycles: 5
  pi_controller:
    mode: open_loop
  hysteresis_analyzer:
    input_signal: piezo_voltage
    hysteresis_limit_percent: 100.0
analysis:
  kind: cycles
  gauge: true
checks:
- metric: peak_to_peak_m
  max: 3.0e-05
  source: 'Section 4.3: the sine stays within the allowed stroke; Table 5: +-15 um'
