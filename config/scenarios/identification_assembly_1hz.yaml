# Issue 18: the identification run the tuned profile's compensator and gains come from
# The mounted APA + flapper assembly (the plant every other run drives) open loop with the 0-150 V
# triangle at 1 Hz that Table 12 was fitted on (Section 3.4.5), the laser at the nozzle point. The
# campaign fits a Bouc-Wen set to its bag with `identify` at the design stroke gain (coupling x
# lever, Section 3.5.2 and Table 13); the tuned profile's compensator holds that set and its gains
# are `tune` on it (scenario.TUNED_GAINS['assembly']). The thesis profile keeps the bare-APA fit,
# as the thesis did. The fit sees what the laser sees: the mounted stack and the flapper's play,
# not the plant's parameters. The thesis measured this test on the bare APA only (Table 15,
# 1 Hz triangle, 13.84 %), the figure shown beside it; mounted, the loop is wider (the assembly's
# Bouc-Wen A x 1.6, docs/model.md section 9: 29.5 % over 0-150 V), so the check is that it lies
# above Table 15's band. A tuned-profile run: the thesis profile's x1.5 band is for figures the
# thesis measured on this setup.
name: identification_assembly_1hz
reproduces: Issue 18 identification run for the tuned profile (mounted assembly, 1 Hz triangle)
description: 'The mounted APA + flapper assembly driven open loop with the 0-150 V triangle at 1 Hz
  that Table 12 was fitted on (Section 3.4.5), the laser at the nozzle point. The campaign fits the
  tuned profile''s compensator to this bag with identify (design stroke gain); the thesis profile
  keeps the bare-APA fit.'
differences: >-
  the mounted assembly's wider loop (A x 1.6), which the thesis never measured open
  loop at 0-150 V; the fit becomes the tuned profile's compensator
thesis:
  hysteresis_percent: 13.84
identifies: true
identified_model: assembly
profiles: [tuned]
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
  hysteresis_analyzer:
    input_signal: piezo_voltage
    hysteresis_limit_percent: 100.0
    stroke_limit_m: 0.001
analysis:
  kind: cycles
checks:
- metric: hysteresis_percent
  min: 14.97
  source: 'above Table 15''s band (bare APA): the mounted stack''s wider loop (docs/model.md section 9)'
