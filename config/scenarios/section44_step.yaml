# Section 4.4, Fig. 69; Table 7
# Closed-loop step of 10 um at the flapper at t = 2 ms, PI on the strain gauge, 10 kHz loop. The
# thesis measured a 1.15 ms rise time; Table 7 asks rise < 2 ms, settling < 5 ms to 1 %,
# overshoot < 10 %, undershoot < 1 %. The laser runs at the loop rate here so the step is
# resolved (a 1 kHz laser would quantise the rise time to 1 ms).
name: section44_step
reproduces: Section 4.4, Fig. 69; Table 7
description: Closed-loop step of 10 um at the flapper at t = 2 ms, PI on the strain gauge, 10 kHz
  loop. The thesis measured a 1.15 ms rise time; Table 7 asks rise < 2 ms, settling < 5 ms to 1 %,
  overshoot < 10 %, undershoot < 1 %. The laser runs at the loop rate here so the step is resolved
  (a 1 kHz laser would quantise the rise time to 1 ms).
differences: >-
  the thesis's step used another controller (K_p 250 V/um); on the thesis's PI the
  mounted stack's smaller slope after the reversal (d - A) slows the rise; tuned meets
  Table 7
thesis:
  rise_time_s: 0.00115
profiles: [thesis, tuned]
control_rate_hz: 10000.0
quick: true
nodes:
  reference_generator:
    kind: step
    unit: m
    amplitude: 1.0e-05
    offset: 0.0
    t_step: 0.002
    duration_s: 0.03
  pi_controller:
    mode: pi
  plant_simulator:
    laser_rate_hz: 0.0
  hysteresis_analyzer:
    sample_rate_hz: 0.0
analysis:
  kind: step
checks:
- metric: rise_time_s
  profile: tuned
  max: 0.002
  source: Table 7
- metric: settling_time_s
  profile: tuned
  max: 0.005
  source: Table 7
- metric: overshoot_percent
  profile: tuned
  max: 10.0
  source: Table 7
- metric: undershoot_percent
  profile: tuned
  max: 1.0
  source: Table 7
