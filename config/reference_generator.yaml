# Parameters of reference_generator with the thesis defaults (Temeltürk 2018). SI units.
# Load with: ros2 run piezo_flapper_ros reference_generator --ros-args --params-file config/reference_generator.yaml
# Doubles must be written with a decimal point or exponent (1.0, not 1).
/**:
  ros__parameters:
    # Reference waveform; Sections 4.2-4.4
    kind: 'sine'
    # 'm': displacement at the flapper; 'V': piezo voltage (open loop); REP 103
    unit: 'm'
    # Amplitude (half peak-to-peak) of sine/triangle/chirp; step height [m or V]; Table 16: 0-15 um
    amplitude: 7.5e-06
    # Offset (sine/triangle: mean; step/chirp: start value) [m or V]; Table 16: 0-15 um
    offset: 7.5e-06
    # Sine/triangle frequency [Hz]; Table 16: 0.05/1/10 Hz
    frequency_hz: 1.0
    # Number of periods (sine, triangle, ramp); Section 4.3: 5 cycles
    cycles: 5
    # Ramp start/end value [m or V]; Fig. 59: 2.5 V at the amplifier input = 50 V at the piezo
    high: 50.0
    # Ramp turning value [m or V]; Fig. 59: 0 V
    low: 0.0
    # Ramp time for each way [s]; Fig. 59: 10 s
    leg_s: 10.0
    # Step time [s]
    t_step: 0.002
    # Length of a step or chirp run [s]; Section 4.4: chirp 100 s
    duration_s: 0.02
    # Chirp start frequency [Hz]; Section 4.4: 0.1 Hz
    f0_hz: 0.1
    # Chirp end frequency [Hz]; Section 4.4: 100 Hz; Appendix D: 2000 Hz
    f1_hz: 100.0
    # Chirp frequency law
    method: 'linear'
    # Plant time the waveform starts at; before it the reference holds the waveform's
    # start value (a settle period: the loop's first round trips) [s]; read-only
    start_s: 0.0
    # Step rate, the same as the plant's: sets the lookahead step [Hz]; read-only;
    # 0: the plant's default, 10 kHz in simulated time, 1 kHz in real time
    control_rate_hz: 0.0
    # Send the first reference only once this many subscribers see `reference` (the
    # plant re-sends a step nobody answered, so the start waits) []; 0: no wait.
    # The graph runner (piezo_flapper_ros.graph) sets 3 in lockstep (compensator,
    # controller, analyzer), plus its listeners on `reference`
    min_subscribers: 0
