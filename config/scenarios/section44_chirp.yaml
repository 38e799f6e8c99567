# Section 4.4, Fig. 70
# The thesis's chirp: 0.1-100 Hz in 100 s, closed loop, 1 um around 7.5 um. The thesis saw the
# magnitude still above -3 dB at 100 Hz. A 2 kHz loop (tuned profile: tune's 2 kHz gains, scenario.TUNED_GAINS)
# keeps the 100 s run affordable; the bandwidth check is the thesis's (> 100 Hz) since the sweep
# stops there.
name: section44_chirp
reproduces: Section 4.4, Fig. 70
description: 'The thesis''s chirp: 0.1-100 Hz in 100 s, closed loop, 1 um around 7.5 um. The thesis
  saw the magnitude still above -3 dB at 100 Hz. A 2 kHz loop (tuned profile: tune''s 2 kHz gains,
  scenario.TUNED_GAINS) keeps the 100 s run affordable; the bandwidth check is the thesis''s (> 100 Hz) since the
  sweep stops there.'
differences: >-
  thesis profile: the thesis's PI has the lower small-signal bandwidth on the mounted
  stack; tuned: Table 7's > 150 Hz
thesis:
  bandwidth_3db_hz: 100.0
profiles: [thesis, tuned]
control_rate_hz: 2000.0
nodes:
  reference_generator:
    kind: chirp
    unit: m
    amplitude: 1.0e-06
    offset: 7.5e-06
    f0_hz: 0.1
    f1_hz: 100.0
    duration_s: 100.0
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
  min: 100.0
  source: Section 4.4 / Fig. 70 (both profiles)
