# Parameters of hardware_bridge with their defaults (Temeltürk 2018, Section 3.6 bench). SI units.
# Load with: ros2 run piezo_flapper_ros hardware_bridge --ros-args --params-file config/hardware_bridge.yaml
# Same topics and, where they mean the same, the same parameter names as plant_simulator
# (docs/protocol.md). Doubles must be written with a decimal point or exponent (1.0, not 1).
/**:
  ros__parameters:
    # I/O behind the bridge: 'udp' (real-time target, docs/protocol.md) or 'nidaqmx' (a DAQ on this host); Section 3.6; read-only
    backend: 'udp'
    # Address of the real-time target; read-only
    target_host: '127.0.0.1'
    # Path of the file holding the key shared with the target (mode 0600, at least 32 bytes; the key itself is never a parameter); udp backend; docs/protocol.md, Key handling; read-only
    key_file: ''
    # UDP port of the real-time target; docs/protocol.md; read-only
    target_port: 15230
    # UDP port the bridge binds, on the interface that routes to target_host only (0: any free port); read-only
    local_port: 0
    # Sample rate of the target's loop (must match it) [Hz]; Section 1.4: laser at 1 kHz; read-only
    control_rate_hz: 1000.0
    # Ask the target to stream (false: target idles at safe_voltage)
    running: true
    # Start only when this many subscribers see `measurement`
    min_subscribers: 1
    # Stop the stream after this much target time (0: never) [s]
    duration_s: 0.0
    # No fresh drive for this long ramps the drive to safe_voltage and raises a fault [s]; Section 3.6 emergency stop
    command_timeout_s: 0.05
    # Piezo voltage driven to on a fault [V]
    safe_voltage: 0.0
    # Lowest drive (piezo) voltage let through [V]; Section 3.6: -20 V, or tighter
    v_min: -20.0
    # Highest drive (piezo) voltage let through [V]; Section 3.6: +150 V, or tighter
    v_max: 150.0
    # Largest drive change per second let through [V/s]; Table 7: a 2 ms rise to 15 um needs ~45 V/2 ms = 2.3e4 V/s; amplifier 1.55e6 V/s
    slew_limit_v_per_s: 100000.0
    # Displacement the emergency stop watches; Section 3.6: the laser sees the flapper
    estop_signal: 'laser'
    # Lowest flapper displacement allowed [m]; Table 5: +-15 um stroke, + Table 7: 10 % overshoot
    estop_min_m: -1.65e-05
    # Highest flapper displacement allowed [m]; Table 5: +-15 um stroke, + Table 7: 10 % overshoot
    estop_max_m: 1.65e-05
    # Consecutive samples outside the window that latch the stop (1: the first one); a single noisy laser sample must not trip it
    estop_samples: 3
    # Set true to clear a latched emergency stop (reads back false once done)
    estop_reset: false
    # No packet from the target for this long raises a fault [s]
    target_timeout_s: 0.1
    # Period of the heartbeat to the target [s]
    heartbeat_period_s: 0.05
    # SCHED_FIFO priority of all bridge threads (0: normal scheduling; needs root or CAP_SYS_NICE); docs/protocol.md; read-only
    realtime_priority: 0
    # Period of the diagnostics message (wall time) [s]
    diagnostics_period_s: 0.1
    # Piezo volts per AO volt (LA75C) [V/V]; Section 4.2: gain 20; read-only
    amp_gain: 20.0
    # Laser AI volts per metre [V/m]; ILD2300-2: 10 V over 2 mm; read-only
    laser_gain_v_per_m: 5000.0
    # Laser AI volts at flapper zero [V]; mid-range mounting; read-only
    laser_offset_v: 5.0
    # Strain-gauge AI volts per metre at the flapper point [V/m]; SG75: 10 V over the 82 um free stroke (Table 6); read-only
    strain_gauge_gain_v_per_m: 121951.21951219512
    # Strain-gauge AI volts at zero [V]; read-only
    strain_gauge_offset_v: 0.0
    # Amplifier monitor AI volts per piezo volt [V/V]; LA75C monitor: 1/20; read-only
    monitor_gain: 0.05
    # nidaqmx backend: AO channel to the amplifier; NI 9264; read-only
    daqmx_ao_channel: 'cDAQ1Mod1/ao0'
    # nidaqmx backend: AI channels laser, strain gauge, amplifier monitor; NI 9239; read-only
    daqmx_ai_channels: 'cDAQ1Mod2/ai0:2'
