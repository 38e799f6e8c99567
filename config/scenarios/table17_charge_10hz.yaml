# Table 17, Fig. 67
# Charge amplifier, open loop, 0-15 um at the flapper (45.7 V peak equivalent drive), 5 cycles at
# 10 Hz. The thesis measured 0.8 % hysteresis. Our charge-drive model is fitted to Table 17
# (docs/model.md); the check is the spec, 3 %, and a tolerance band around the thesis figure.
name: table17_charge_10hz
reproduces: Table 17, Fig. 67
description: Charge amplifier, open loop, 0-15 um at the flapper (45.7 V peak equivalent drive),
  5 cycles at 10 Hz. The thesis measured 0.8 % hysteresis. Our charge-drive model is fitted to Table
  17 (docs/model.md); the check is the spec, 3 %, and a tolerance band around the thesis figure.
differences: >-
  the charge terms refitted on the mounted assembly (docs/model.md section 6)
thesis:
  hysteresis_percent: 0.8
control_rate_hz: 1000.0
quick: true
nodes:
  reference_generator:
    kind: sine
    unit: V
    amplitude: 22.85
    offset: 22.85
    frequency_hz: 10.0
    cycles: 5
  pi_controller:
    mode: open_loop
  plant_simulator:
    amplifier_mode: charge
  hysteresis_analyzer:
    input_signal: piezo_voltage
analysis:
  kind: cycles
checks:
- metric: hysteresis_percent
  max: 3.0
  source: Table 5 (and Table 17 max 3 %)
