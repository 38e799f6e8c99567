# Section 4.4, Fig. 70 (short sweep)
# A short closed-loop sweep, 1-300 Hz in 2 s at 1 um around 7.5 um, PI alone at 10 kHz,
# laser at the loop rate: the quick stand-in for the thesis's 100 s 0.1-100 Hz chirp
# (section44_chirp). Table 7 asks > 150 Hz at -3 dB or 90 deg; the thesis saw the magnitude still
# above -3 dB at 100 Hz.
name: section44_chirp_quick
reproduces: Section 4.4, Fig. 70 (short sweep)
description: 'A short closed-loop sweep, 1-300 Hz in 2 s at 1 um around 7.5 um, PI alone
  at 10 kHz, laser at the loop rate: the quick stand-in for the thesis''s 100 s 0.1-100 Hz chirp
  (section44_chirp). Table 7 asks > 150 Hz at -3 dB or 90 deg; the thesis saw the magnitude still
  above -3 dB at 100 Hz.'
differences: >-
  thesis profile: the thesis's PI has the lower small-signal bandwidth on the mounted
  stack; tuned: Table 7's > 150 Hz
thesis:
  bandwidth_3db_hz: 100.0
profiles: [thesis, tuned]
control_rate_hz: 10000.0
quick: true
nodes:
  reference_generator:
    kind: chirp
    unit: m
    amplitude: 1.0e-06
    offset: 7.5e-06
    f0_hz: 1.0
    f1_hz: 300.0
    duration_s: 2.0
    method: linear
  pi_controller:
    mode: pi
  plant_simulator:
    laser_rate_hz: 0.0
  hysteresis_analyzer:
    sample_rate_hz: 0.0
analysis:
  kind: chirp
checks:
- metric: bandwidth_3db_hz
  profile: tuned
  min: 150.0
  source: Table 7
- metric: bandwidth_3db_hz
  profile: thesis
  min: 100.0
  source: Section 4.4 / Fig. 70 (magnitude above -3 dB at 100 Hz)
