# Table 17, Fig. 66
# Charge amplifier, open loop, 0-15 um at the flapper (45.7 V peak equivalent drive), 5 cycles at
# 1 Hz. The thesis measured 3.0 % hysteresis. Our charge-drive model is fitted to Table 17
# (docs/model.md); the check is the spec, 3 %, and a tolerance band around the thesis figure.
name: table17_charge_1hz
reproduces: Table 17, Fig. 66
description: Charge amplifier, open loop, 0-15 um at the flapper (45.7 V peak equivalent drive),
  5 cycles at 1 Hz. The thesis measured 3.0 % hysteresis. Our charge-drive model is fitted to Table
  17 (docs/model.md); the check is the spec, 3 %, and a tolerance band around the thesis figure.
differences: >-
  the charge terms refitted on the mounted assembly (docs/model.md section 6); below
  the charge amplifier's DC corner the voltage loop returns
thesis:
  hysteresis_percent: 3.0
control_rate_hz: 1000.0
quick: false
nodes:
  reference_generator:
    kind: sine
    unit: V
    amplitude: 22.85
    offset: 22.85
    frequency_hz: 1.0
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
