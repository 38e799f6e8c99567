# Parameters of pi_controller with the thesis defaults (Temeltürk 2018). SI units.
# Load with: ros2 run piezo_flapper_ros pi_controller --ros-args --params-file config/pi_controller.yaml
# Doubles must be written with a decimal point or exponent (1.0, not 1).
/**:
  ros__parameters:
    # Operating mode; Section 4.3, Fig. 41
    mode: 'pi_feedforward'
    # Measurement the PI closes the loop on; Section 3.7: the strain gauge on the APA
    feedback: 'strain_gauge'
    # Proportional gain [V/m]; tuned on the model to Table 7, docs/model.md
    kp: 100000.0
    # Integral gain [V/(m s)]; tuned on the model to Table 7, docs/model.md
    ki: 5000000000.0
    # Lowest drive (piezo) voltage [V]; Section 3.6: -20 V
    u_min: -20.0
    # Highest drive (piezo) voltage [V]; Section 3.6: +150 V
    u_max: 150.0
    # Anti-windup strategy; control_toolbox strategies
    antiwindup: 'back_calculation'
    # Back-calculation time constant (0: kp/ki) [s]; control_toolbox
    tracking_time_constant: 0.0
    # Nominal step rate, sets the first step dt (0: the plant's default, 10 kHz in simulated time, 1 kHz in real time) [Hz]; plant_simulator.control_rate; read-only
    control_rate_hz: 0.0
    # Real time at 1 kHz: use kp 1.0e6 and ki 1.5e9 instead (pi_controller.REALTIME_GAINS, docs/performance.md)
    # Real time: a measurement older than this on arrival (node clock minus its stamp) is skipped unanswered: the plant refuses a drive that late as stale (plant_simulator's and hardware_bridge's command_timeout_s), and a controller answering a backlog in order never catches up (0: answer every sample; simulated time: never skipped) [s]; plant_simulator.command_timeout_s
    max_sample_age_s: 0.05
    # A joining controller (join_held_voltage) takes its reference from the displacement measured at the join to the true one over this time, so a restart after a watchdog fault comes back along a ramp, not with a step response (0: at once) [s]; docs/faults.md
    join_ramp_s: 0.2
    # Start from the voltage the stack holds (the first drive equals it, the integral takes up the difference): auto = in real time, and in simulated time when the stack holds more than 1 mV (a fresh simulated run starts as core.loop.simulate does); docs/faults.md; read-only
    join_held_voltage: 'auto'
