# Parameters of bouc_wen_compensator with the thesis defaults (Temeltürk 2018). SI units.
# Load with: ros2 run piezo_flapper_ros bouc_wen_compensator --ros-args --params-file config/bouc_wen_compensator.yaml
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
    # Lowest amplifier output (piezo) voltage [V]; Section 3.6: -20 V
    v_min: -20.0
    # Highest amplifier output (piezo) voltage [V]; Section 3.6: +150 V
    v_max: 150.0
    # Flapper-point metres per metre of free stroke (coupling x lever) [m/m]; Section 3.5.2 x Table 13: 0.685 x 0.8
    stroke_gain: 0.5483731019522777
