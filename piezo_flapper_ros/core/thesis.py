"""Numbers taken from the thesis, in SI units, each with where it comes from.

Temeltürk, "Structural design and experimental verification of a flapper mechanism
comprising piezoelectric actuator", MSc thesis, METU, 2018. Tables and equations are
cited by their numbers there. Every default elsewhere in the package points back here.
Where the thesis contradicts itself the choice is explained in docs/model.md.
"""

UM = 1e-6  # metres per micrometre

# Table 5: design specifications.
SPEC_STROKE_M = 15.0 * UM            # stroke < +-15 um at the flapper
SPEC_HYSTERESIS_PERCENT = 3.0        # hysteresis < 3 %
SPEC_RESONANCE_HZ = 500.0            # fundamental resonance of structure with APA > 500 Hz
SPEC_ENVELOPE_M = (0.030, 0.050, 0.060)  # geometrical limitation < 30 x 50 x 60 mm

# Table 6: CEDRAT APA60SM catalogue values.
APA_FREE_STROKE_M = 82.0 * UM        # max. no-load displacement
APA_MAX_FORCE_N = 105.0              # blocked force
APA_STIFFNESS_N_PER_M = 1.287e6      # 1.287 N/um
APA_RESONANCE_FREE_FREE_HZ = 10235.0
APA_RESONANCE_FIXED_FREE_HZ = 2802.0
APA_CAPACITANCE_F = 1.55e-6          # 1.55 uF
APA_MASS_KG = 0.010
APA_ENVELOPE_M = (0.013, 0.0269, 0.0115)  # height x length x width

# Table 7: desired step and frequency response.
SPEC_RISE_TIME_S = 2e-3
SPEC_SETTLING_TIME_S = 5e-3
SPEC_SETTLING_BAND = 0.01            # settling percentage 1 %
SPEC_OVERSHOOT_PERCENT = 10.0
SPEC_UNDERSHOOT_PERCENT = 1.0
SPEC_BANDWIDTH_HZ = 150.0            # > 150 Hz at -3 dB or 90 deg

# Section 3.2 / 3.6: LA75C amplifier.
AMP_GAIN = 20.0                      # Section 4.2/4.3: "voltage amplifier with a gain of 20"
AMP_INPUT_MIN_V = -1.0
AMP_INPUT_MAX_V = 7.5
AMP_OUTPUT_MIN_V = -20.0             # Section 3.6: -20 to +150 V
AMP_OUTPUT_MAX_V = 150.0
AMP_CURRENT_LIMIT_A = 2.4            # Section 3.6: 2400 mA continuous peak
# Current limit into the APA capacitance bounds dV/dt: I/C = 1.548e6 V/s.
AMP_SLEW_V_PER_S = AMP_CURRENT_LIMIT_A / APA_CAPACITANCE_F

# Table 8: APA60SM piezo stack.
STACK_LAYERS = 200
STACK_LAYER_THICKNESS_M = 100 * UM
STACK_D33_M_PER_V = 5.93e-10

# Table 9: APA lever geometry.
APA_ARM_LENGTH_M = 10.28e-3          # l
APA_ARM_ANGLE_DEG = 12.0             # alpha'

# Table 10: FEA results.
FEA_BLOCKED_FORCE_N = 118.0
FEA_FREE_STROKE_M = 80.9 * UM
FEA_FIXED_FREE_HZ = 2940.0

# Table 11: Simulink parameters (see docs/model.md: k/m gives 18 kHz, not the measured mode).
T11_D_UM_PER_V = 0.1447
T11_MASS_KG = 0.0038
T11_DAMPING_NS_PER_M = 150.0
T11_STIFFNESS_N_PER_M = 50e6
T11_FLEXURE_GAIN = 4.3

# Table 12: Bouc-Wen parameters identified from the 1 Hz triangle test (Section 3.4.5).
# With h in um and V in volts (Fig. 15/16), A and d are in um/V and, for n = 1, B and C
# in 1/V. Converted to SI: A and d in m/V, B and C unchanged.
BW_TABLE12 = {'A': 0.202306275 * UM, 'B': 0.024332686, 'C': 0.002060996,
              'd': 0.602451096 * UM, 'n': 1.0}

# Table 15: per-frequency Bouc-Wen sets (A, B, C) with the hysteresis error the thesis
# reports for each. d and n are not listed there: Table 12's d and n = 1 are used.
# A is in um/V as printed (converted to m/V where the named sets are built).
BW_TABLE15 = {
    '0.05Hz_sine': {'A': 0.3082, 'B': 0.0405, 'C': -1.21e-2, 'hys_percent': 11.76},
    '0.05Hz_triangle': {'A': 0.2394, 'B': 0.0710, 'C': -3.51e-2, 'hys_percent': 11.68},
    '0.1Hz_sine': {'A': 0.1752, 'B': 0.0320, 'C': -8.00e-3, 'hys_percent': 12.41},
    '0.1Hz_triangle': {'A': 0.1791, 'B': 0.0406, 'C': -1.70e-2, 'hys_percent': 10.26},
    '0.5Hz_sine': {'A': 0.1969, 'B': 0.0403, 'C': -1.54e-2, 'hys_percent': 13.83},
    '0.5Hz_triangle': {'A': 0.19685, 'B': 0.0413, 'C': -1.52e-2, 'hys_percent': 12.89},
    '1Hz_sine': {'A': 0.3543, 'B': 0.0412, 'C': 4.30e-3, 'hys_percent': 14.97},
    '1Hz_triangle': {'A': 0.2327, 'B': 0.0175, 'C': 3.60e-3, 'hys_percent': 13.84},
}
TABLE15_HYSTERESIS_BAND_PERCENT = (10.26, 14.97)

# Table 13: flapper lever and torque motor moment.
FLAPPER_DP_M = 4.5e-3                # actuator distance from the centre of rotation
FLAPPER_DF_M = 3.6e-3                # distance of the point whose displacement is wanted
TORQUE_MOTOR_MOMENT_NM = 28.2e-3

# Section 3.5.2: flapper stiffness from the FEA point (24.2 um at 75 V).
K_APA_N_PER_M = 1.264e6              # the value the thesis uses in its formula (Table 6: 1.287)
K_FLAPPER_N_PER_M = 0.58e6
FEA_FLAPPER_POINT_M = 24.2 * UM
FEA_FLAPPER_POINT_V = 75.0

# Section 3.7: assembled fundamental mode found with a chirp.
ASSEMBLY_MODE_HZ = 1645.0
# Section 3.7: measurement noise about 0.1 um.
SENSOR_NOISE_M = 0.1 * UM
# Section 1.4: laser sensor sampling at 1 kHz.
LASER_RATE_HZ = 1000.0

# Section 4.3 / Fig. 60: ramp at the amplifier input, 2.5 V -> 0 -> 2.5 V, 10 s each way.
RAMP_HIGH_INPUT_V = 2.5
RAMP_LEG_S = 10.0
FIG60_OPEN_LOOP_HYS_PERCENT = 12.6
FIG60_COMPENSATED_HYS_PERCENT = 5.26
FIG61_PI_HYS_PERCENT = 1.2           # (9.823 - 9.593) / 19 um

# Table 16: closed loop 0-15 um, 5 cycles; hysteresis % (PI, PI + compensator).
TABLE16 = {0.05: (1.3, 1.0), 1.0: (1.7, 1.5), 10.0: (7.0, 2.0)}
CLOSED_LOOP_STROKE_M = 15.0 * UM
# Section 4.2 (Figs. 48-56): model-vs-measurement differences are quoted per 80 um of full
# stroke, max |difference| at each test frequency, sine and triangle (about 2 % or less).
MODEL_ERROR_STROKE_M = 80.0 * UM
MODEL_ERROR_PERCENT = {'sine': {0.05: 1.6, 0.1: 1.7, 0.5: 2.3, 1.0: 2.0},
                       'triangle': {0.05: 0.8, 0.1: 0.7, 0.5: 0.9, 1.0: 1.1}}
CYCLES = 5

# Table 17: charge amplifier, open loop, 0-15 um, 5 cycles; hysteresis %.
TABLE17 = {1.0: 3.0, 10.0: 0.8, 100.0: 1.8}
# What charge drive leaves of voltage drive's hysteresis, as the thesis measured it:
# Table 17 at 10 Hz (above the DC corner, below the dynamics) over Table 15's 1 Hz sine,
# the nearest voltage-drive sine. The compensator's seed, never the plant's fitted value.
CHARGE_HYSTERESIS_RATIO = TABLE17[10.0] / BW_TABLE15['1Hz_sine']['hys_percent']

# Section 4.4: step rise time and the chirp.
STEP_RISE_TIME_S = 1.15e-3
CHIRP_F0_HZ = 0.1
CHIRP_F1_HZ = 100.0
CHIRP_DURATION_S = 100.0
# Appendix D: model chirp 0.1-2000 Hz at 20 um.
MODEL_CHIRP_F1_HZ = 2000.0
MODEL_CHIRP_AMPLITUDE_M = 20.0 * UM

# Section 4.3: drive voltage for 15 um at the flapper (about 45 V).
V_REF_15UM_V = 45.0
