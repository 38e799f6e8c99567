# Parameters of plant_simulator with the thesis defaults (Temeltürk 2018). SI units.
# bouc_wen_* is the bare APA (Table 12); the assembly terms below are what the flapper adds.
# Load with: ros2 run piezo_flapper_ros plant_simulator --ros-args --params-file config/plant_simulator.yaml
# Doubles must be written with a decimal point or exponent (1.0, not 1).
/**:
  ros__parameters:
    # Bouc-Wen loop-width parameter A [m/V]; Table 12 (0.2023 um/V)
    bouc_wen_A: 2.02306275e-07
    # Bouc-Wen parameter B (beta) [1/V]; Table 12
    bouc_wen_B: 0.024332686
    # Bouc-Wen parameter C (gamma) [1/V]; Table 12
    bouc_wen_C: 0.002060996
    # Piezo constant d of y = d*V - h [m/V]; Table 12 (0.6025 um/V)
    bouc_wen_d: 6.02451096e-07
    # Bouc-Wen smoothness exponent n [1]; Section 3.4.3: n = 1
    bouc_wen_n: 1.0
    # Assembled fundamental mode of APA + flapper [Hz]; Section 3.7: 1645 Hz by chirp
    mode_hz: 1645.0
    # Damping ratio of the mode [1]; Table 11: b/(2 sqrt(k m)) = 0.172
    damping_ratio: 0.17206180040292132
    # Static fraction of free stroke left under the flapper load, K_APA/(K_APA+K_flapper) [1]; Section 3.5.2: 1.264/(1.264+0.58)
    coupling: 0.6854663774403471
    # Nozzle-point displacement per APA-tip displacement, d_f/d_p [1]; Table 13: 3.6/4.5
    lever: 0.8
    # Amplifier driving the stack (auto: chosen from the drive frequency, docs/beyond_thesis_plant.md); Section 3.6 (LA75C voltage) / Section 4.3 (charge)
    amplifier_mode: 'voltage'
    # Lowest amplifier output (piezo) voltage [V]; Section 3.6: -20 V
    v_min: -20.0
    # Highest amplifier output (piezo) voltage [V]; Section 3.6: +150 V
    v_max: 150.0
    # Amplifier slew limit, current limit / capacitance [V/s]; Section 3.6 2.4 A, Table 6 1.55 uF
    slew_v_per_s: 1548387.0967741935
    # Amplifier first-order bandwidth [Hz]; full-power bandwidth slew/(pi*170 V), docs/model.md
    amp_bandwidth_hz: 2899.2171796626094
    # Charge drive: share of the voltage-drive hysteresis left above the corner [1]; fitted to Table 17, docs/model.md
    charge_hysteresis_factor: 0.05
    # Charge drive: DC-stabilisation corner below which the stack is voltage driven [Hz]; fitted to Table 17, docs/model.md
    charge_corner_hz: 0.1
    # Internal integration rate of the plant [Hz]; docs/model.md; read-only
    internal_rate_hz: 100000.0
    # Strain-gauge sample rate (0: every control step) [Hz]; Section 3.6 (SG75); read-only
    strain_gauge_rate_hz: 0.0
    # Laser (ILD2300) sample rate (0: every control step) [Hz]; Section 1.4: 1000 Hz; read-only
    laser_rate_hz: 1000.0
    # Strain-gauge noise, 1 sigma [m]; Section 3.7: ~0.1 um amplitude read as 3 sigma
    strain_gauge_noise_m: 3.3333333333333334e-08
    # Laser noise, 1 sigma [m]; Section 3.7: ~0.1 um amplitude read as 3 sigma
    laser_noise_m: 3.3333333333333334e-08
    # Strain-gauge quantisation step [m]; Table 6: 1 nm resolution
    strain_gauge_quantum_m: 1.0e-09
    # Laser quantisation step [m]; Table 6: 1 nm resolution
    laser_quantum_m: 1.0e-09
    # Seed of the sensor noise (runs are reproducible); read-only
    seed: 0
    # Beyond the thesis (issue 10, docs/beyond_thesis_plant.md): off by default
    # Bouc-Wen A follows the input rate (the hysteresis growth of Table 15), else Table 12's fixed set; docs/beyond_thesis_plant.md
    rate_dependent: false
    # Rate law: open-loop 0-150 V hysteresis at 1 Hz [%]; least squares on Table 15
    rate_law_hys_ref_percent: 14.168925374915752
    # Rate law: hysteresis growth per decade of frequency [%/decade]; least squares on Table 15
    rate_law_slope_percent_per_decade: 2.25040987493703
    # amplifier_mode 'auto': voltage drive below, charge drive above this dominant drive frequency [Hz]; Section 5.3: 10 Hz
    drive_select_crossover_hz: 10.0
    # amplifier_mode 'auto': the side the crossover frequency itself belongs to; Table 16 ran 10 Hz on voltage drive
    drive_select_boundary: 'voltage'
    # amplifier_mode 'auto': least time between two hand-overs [s]; 5 cycles at 10 Hz (Tables 16/17)
    drive_select_min_dwell_s: 0.5
    # Largest stack-voltage change a voltage/charge hand-over adds per control step [V]; 0.1 um sensor noise (Section 3.7) / (d coupling lever)
    max_handover_step_v: 0.3026927764717832
    # The thesis's hardware against its model (issue 18, docs/model.md section 9)
    # The flapper is mounted on the APA (false: the bare APA of Table 12 / Table 15); Sections 3.4.5, 4.2
    flapper_mounted: true
    # Mounted assembly's Bouc-Wen A over the bare APA's [1]; Fig. 60, docs/model.md section 9
    assembly_hysteresis_factor: 0.75
    # Mounted assembly's Bouc-Wen B over the bare APA's [1]; Fig. 60, Table 15's B range
    assembly_shape_factor: 2.5
    # Half-width of the play (lost motion) between APA tip (gauge) and nozzle point (laser) [m]; Table 16 at 0.05 Hz, Fig. 61
    flapper_hysteresis_m: 1.0e-07
    # Control step rate (one drive command per step; 0: the time mode's default, 10 kHz lockstep, 1 kHz real time) [Hz]; docs/model.md: Table 7 needs several kHz in simulation; Section 1.4: the laser samples at 1 kHz, the rate this host sustains in real time (docs/performance.md); read-only
    control_rate_hz: 0.0
    # lockstep: simulated time, plant owns /clock; realtime: wall-clock steps; read-only
    time_mode: 'lockstep'
    # Step the plant (false: hold, for a runner that starts it once the graph is up)
    running: true
    # Start only when this many subscribers see `measurement`
    min_subscribers: 1
    # Stop stepping after this much plant time (0: never) [s]
    duration_s: 0.0
    # Wall time without the drive for the current step before the measurement is published again [s]
    lockstep_timeout_s: 1.0
    # Lockstep: wall time without the drive for the current step before the plant raises a command-timeout fault and steps on its own at safe_voltage, one step per 10 ms wall poll, until a drive comes back (0: off) [s]; Section 3.6 emergency stop; 5 x lockstep_timeout_s so re-sending gets its chances first and a slow graph never trips it (docs/performance.md)
    lockstep_watchdog_s: 5.0
    # Real time: no fresh drive received for this long drives the stack to safe_voltage and raises a fault [s]; Section 3.6 emergency stop
    command_timeout_s: 0.05
    # Voltage applied on a command timeout [V]
    safe_voltage: 0.0
    # Lockstep: publish /clock every this much plant time (the other nodes pair by stamp, so their clocks only need to follow, not lead) [s]; docs/performance.md; read-only
    clock_period_s: 0.001
    # Publish `applied_drive`: for every control interval, the voltage in force over it and the age of the sample it answered (the run's real-time timing, interval by interval, for the bag); docs/performance.md; read-only
    publish_applied: false
    # Period of the diagnostics message (plant time) [s]
    diagnostics_period_s: 0.1
