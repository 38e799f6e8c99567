# Parameters of hysteresis_analyzer with the thesis defaults (Temeltürk 2018). SI units.
# Load with: ros2 run piezo_flapper_ros hysteresis_analyzer --ros-args --params-file config/hysteresis_analyzer.yaml
# Doubles must be written with a decimal point or exponent (1.0, not 1).
/**:
  ros__parameters:
    # Reference period: one analysis per period [s]; Table 16: 1/f; read-only
    period_s: 1.0
    # Plant time cycle 0 starts at (the reference_generator's start_s) [s]; read-only
    start_s: 0.0
    # Input axis of the loop; Section 4.3; read-only
    input_signal: 'reference'
    # Output axis of the loop; Section 4.3: the laser on the flapper; read-only
    output_signal: 'laser'
    # Analyse the samples on this grid only (0: every step): the laser is sampled and held at its own rate [Hz]; Section 1.4: laser at 1000 Hz for the position tests; read-only
    sample_rate_hz: 1000.0
    # Hysteresis limit [%]; Table 5: < 3 %
    hysteresis_limit_percent: 3.0
    # Max tracking error limit (0: not checked) [m]
    tracking_limit_m: 0.0
    # Largest peak-to-peak stroke allowed [m]; Table 5: +-15 um
    stroke_limit_m: 2.9999999999999997e-05
    # Log a cycle over a limit at most this often, wall time, with the count since the last line (0: never; the WARN status goes on `diagnostics` for every such cycle either way) [s]
    warn_period_s: 5.0
