# Fig. 60 (open loop), Fig. 59 input
# The ramp of Fig. 59: 2.5 V -> 0 -> 2.5 V at the amplifier input (50 V at the piezo after the
# gain of 20), 10 s each way, straight to the plant. The thesis measured 12.6 % hysteresis on the
# flapper. Three cycles: the first starts with the jump from 0 V at rest to the ramp's 50 V
# start, so the inner (second) cycle is the one analysed.
name: fig60_ramp_open_loop
reproduces: Fig. 60 (open loop), Fig. 59 input
description: 'The ramp of Fig. 59: 2.5 V -> 0 -> 2.5 V at the amplifier input (50 V at the piezo
  after the gain of 20), 10 s each way, straight to the plant. The thesis measured 12.6 % hysteresis
  on the flapper. Three cycles: the first starts with the jump from 0 V at rest to the ramp''s 50
  V start, so the inner (second) cycle is the one analysed.'
differences: >-
  the mounted assembly's Bouc-Wen (A x 1.6, B x 0.44 on Table 12's bare-APA fit,
  docs/model.md section 9), read like Fig. 59 on a loop that has not settled
thesis:
  hysteresis_percent: 12.6
control_rate_hz: 1000.0
quick: false
nodes:
  reference_generator:
    kind: ramp
    unit: V
    high: 50.0
    low: 0.0
    leg_s: 10.0
    cycles: 3
  pi_controller:
    mode: open_loop
  hysteresis_analyzer:
    input_signal: piezo_voltage
    hysteresis_limit_percent: 100.0
analysis:
  kind: cycles
checks:
- metric: hysteresis_percent
  min: 5.26
  source: 'Fig. 60: open loop well above the compensated 5.26 %'
