"""The design model (core/design.py) against the thesis's worked examples; design_check.

Where the thesis's arithmetic disagrees with its equations, both readings are computed
and the discrepancy is asserted (docs/design.md).
"""

import json
import math

import pytest

from piezo_flapper_ros.cli import design_check
from piezo_flapper_ros.core import design, thesis
from piezo_flapper_ros.core.design import DesignParameters, ParameterError

UM = 1e-6
L = thesis.APA_ARM_LENGTH_M                      # Table 9: 10.28 mm
ALPHA12 = math.radians(thesis.APA_ARM_ANGLE_DEG)  # Table 9: alpha' = 12 deg
X_P_150 = design.stack_stroke(thesis.STACK_LAYERS, thesis.STACK_D33_M_PER_V, 150.0)
# Section 3.5.2 / 4.3 use an 80 um free stroke and 1.264 N/um in their arithmetic.
X_FREE_SEC352 = 80.0 * UM


# --- Eq. 3.4, Table 8 ---------------------------------------------------------------

def test_stack_stroke_eq_3_4_both_voltages():
    # Eq. 3.4 worked example: "200·5.93e-10·170 = 20.16e-6 m = 17.78 um", said to be at 150 V.
    x170 = design.stack_stroke(thesis.STACK_LAYERS, thesis.STACK_D33_M_PER_V, 170.0)
    assert x170 == pytest.approx(20.16 * UM, abs=0.005 * UM)
    # 17.790 um at 150 V, which the thesis prints truncated as 17.78 um.
    assert X_P_150 == pytest.approx(17.78 * UM, abs=0.011 * UM)
    # The two numbers on that line belong to different voltages: 20.16 um is not 150 V's.
    assert x170 - X_P_150 > 2.0 * UM
    assert x170 / X_P_150 == pytest.approx(170.0 / 150.0, rel=1e-12)


# --- Eq. 3.7-3.11, Table 9 ----------------------------------------------------------

def test_amplification_satisfies_the_lever_geometry_eq_3_5_3_6():
    for deg in (10.0, 12.0, 13.0, 30.0, 60.0):
        alpha = math.radians(deg)
        for x_p in (1 * UM, X_P_150, 100 * UM):
            x_a = design.apa_stroke(design.amplification(L, alpha, x_p), x_p)
            # Eq. 3.5 gives the deformed angle b; Eq. 3.6 must then hold.
            b = math.acos((L * math.cos(alpha) + x_p) / L)
            assert L * math.sin(alpha) - x_a == pytest.approx(L * math.sin(b), abs=1e-15)


def test_amplification_small_signal_limit_is_cot_alpha():
    # Eq. 3.9 as x_p -> 0: A -> cot(alpha); it grows with the stroke.
    assert design.amplification(L, ALPHA12, 0.0) == pytest.approx(1.0 / math.tan(ALPHA12),
                                                                  rel=1e-12)
    assert design.amplification(L, ALPHA12, X_P_150) > 1.0 / math.tan(ALPHA12)
    with pytest.raises(ValueError):
        design.amplification(L, math.radians(0.5), 100 * UM)  # flattens the arm


def test_table9_readings_of_the_amplification():
    # Table 9 states A ~= 4.3 from l = 10.28 mm, alpha' = 12 deg, x_p = 20.16 um.
    a_eq_150 = design.amplification(L, ALPHA12, X_P_150)
    a_eq_170 = design.amplification(L, ALPHA12, 20.16 * UM)
    # Reading 1, the equation: alpha' = 12 deg gives 4.80 (150 V) or 4.82 (170 V), not 4.3.
    assert a_eq_150 - 4.3 > 0.45
    assert a_eq_170 - 4.3 > 0.45
    # Reading 2, the printed arithmetic (mm): 20.16e-3 squared but 14.3e-3 in the linear
    # term, over 20.16 um. It gives 3.40, not 4.3 either.
    s, c = math.sin(ALPHA12), math.cos(ALPHA12)
    lm = L * 1e3
    printed = (lm * s - math.sqrt(lm ** 2 * s ** 2 - 20.16e-3 ** 2 - 2 * lm * c * 14.3e-3)) \
        / 20.16e-3
    assert printed == pytest.approx(3.40, abs=0.005)
    assert a_eq_170 - printed > 1.4  # the mixed x_p alone moves A by 1.4
    # Reading 3: A = 4.3 needs alpha' ~= 13.3 deg ("near 13 deg", not 12).
    alpha_43 = design.arm_angle_for_amplification(L, 4.3, X_P_150)
    assert math.degrees(alpha_43) == pytest.approx(13.0, abs=0.5)
    assert math.degrees(alpha_43) - 12.0 > 1.0
    assert design.amplification(L, alpha_43, X_P_150) == pytest.approx(4.3, rel=1e-10)
    # ... which Eq. 3.10 gives from alpha = 12 deg with a fillet of ~0.32 mm (< l).
    r_f = design.fillet_radius_for_angle(ALPHA12, alpha_43, L)
    assert 0.0 < r_f < L
    assert design.fillet_angle(ALPHA12, L, r_f) == pytest.approx(alpha_43, rel=1e-12)


def test_apa_stroke_analytic_fea_catalogue():
    # Section 3.4.1: "x_a = 4.3 x 17.78 = 76.5 um".
    thesis_reading = design.apa_stroke(4.3, 17.78 * UM)
    assert thesis_reading == pytest.approx(76.5 * UM, abs=0.05 * UM)
    # Section 3.4.2 calls 76.5 (analytic) and 80.9 um (FEA, Table 10) "very close": 5.4 %
    # of the FEA's value.
    assert 1.0 - thesis_reading / thesis.FEA_FREE_STROKE_M == pytest.approx(0.054, abs=0.002)
    # The equation reading (alpha' = 12 deg at 150 V): 85.5 um, within the catalogue
    # tolerance of Table 10's 80.9 um and Table 6's 82 um, as the thesis reading is.
    eq_reading = design.apa_stroke(design.amplification(L, ALPHA12, X_P_150), X_P_150)
    for reference in (thesis.FEA_FREE_STROKE_M, thesis.APA_FREE_STROKE_M):
        for value in (eq_reading, thesis_reading):
            assert abs(value / reference - 1.0) < design.CATALOGUE_TOLERANCE
    assert eq_reading - thesis_reading > 8.0 * UM  # the 12 deg vs 4.3 discrepancy, in um
    report = design.design_report()
    assert report['figures']['apa_stroke']['value'] == pytest.approx(eq_reading, rel=1e-12)


def test_fillet_angle_eq_3_10_invariants():
    assert design.fillet_angle(ALPHA12, L, 0.0) == ALPHA12  # no fillet, no correction
    # At 45 deg, cos - sin = 0: the fillet does not turn the arm.
    assert design.fillet_angle(math.pi / 4, L, 1e-3) == pytest.approx(math.pi / 4, abs=1e-15)
    assert design.fillet_angle(ALPHA12, L, 0.5e-3) > ALPHA12
    with pytest.raises(ValueError):
        design.fillet_radius_for_angle(ALPHA12, ALPHA12 - 0.01, L)


def test_arm_angle_inverse_round_trip():
    for a in (2.0, 4.3, 8.0):
        alpha = design.arm_angle_for_amplification(L, a, X_P_150)
        assert design.amplification(L, alpha, X_P_150) == pytest.approx(a, rel=1e-10)
    with pytest.raises(ValueError):
        design.arm_angle_for_amplification(L, 1e4, X_P_150)  # beyond the steepest angle


def test_forces_and_efficiency_eq_3_12_3_14():
    a = design.amplification(L, ALPHA12, X_P_150)
    x_a = design.apa_stroke(a, X_P_150)
    f_a = design.mechanism_force(thesis.K_APA_N_PER_M, x_a)
    # Eq. 3.13 with the free stroke is the blocked force: 108 N against Table 6's 105 N
    # and Table 10's FEA 118 N.
    assert abs(f_a / thesis.APA_MAX_FORCE_N - 1.0) < design.CATALOGUE_TOLERANCE
    assert f_a < thesis.FEA_BLOCKED_FORCE_N
    for eta in (1.0, 0.5):
        k_p = design.stack_stiffness_for_efficiency(thesis.K_APA_N_PER_M, a, eta)
        f_p = design.piezo_force(k_p, X_P_150)
        assert design.efficiency(f_a, x_a, f_p, X_P_150) == pytest.approx(eta, rel=1e-12)
    # The report computes Eq. 3.12/3.14 once a stack stiffness is given.
    k_p = design.stack_stiffness_for_efficiency(thesis.K_APA_N_PER_M, a, 0.8)
    fig = design.design_report(DesignParameters(stack_stiffness=k_p))['figures']
    assert fig['efficiency']['value'] == pytest.approx(0.8, rel=1e-12)
    assert fig['piezo_force']['value'] == pytest.approx(k_p * X_P_150, rel=1e-12)


# --- Eq. 3.21, Table 13 -------------------------------------------------------------

def test_equivalent_force_eq_3_21():
    # Section 3.5.1: F = 28.2 mNm / 4.5 mm x 3/2 = 9.4 N.
    f = design.equivalent_force(thesis.TORQUE_MOTOR_MOMENT_NM, thesis.FLAPPER_DP_M)
    assert f == pytest.approx(9.4, abs=0.005)
    assert design.equivalent_moment(f, thesis.FLAPPER_DP_M) == pytest.approx(
        thesis.TORQUE_MOTOR_MOMENT_NM, rel=1e-12)
    # Table 13: d_f/d_p = 3.6/4.5.
    assert design.lever_ratio(thesis.FLAPPER_DF_M, thesis.FLAPPER_DP_M) == pytest.approx(0.8)


# --- Section 3.5.2 and 4.3 ----------------------------------------------------------

def test_k_flapper_from_the_fea_point_both_readings():
    # Section 3.5.2: 24.2 um = 80 um x 1.264 N/um x 75/170 V / (1.264 + K) -> K = 0.58 N/um.
    k170 = design.k_flapper_from_point(thesis.FEA_FLAPPER_POINT_M, X_FREE_SEC352, 75.0, 170.0,
                                       thesis.K_APA_N_PER_M)
    assert k170 == pytest.approx(thesis.K_FLAPPER_N_PER_M, abs=0.005e6)
    # The formula's own V/150 gives 0.83 N/um instead.
    k150 = design.k_flapper_from_point(thesis.FEA_FLAPPER_POINT_M, X_FREE_SEC352, 75.0, 150.0,
                                       thesis.K_APA_N_PER_M)
    assert k150 - thesis.K_FLAPPER_N_PER_M > 0.2e6
    # Read as the nozzle point (Fig. 31's "desired point", d_f): the APA tip moved 24.2/0.8
    # um and the flapper is 0.21 N/um, less than half the thesis's value.
    lever = design.lever_ratio(thesis.FLAPPER_DF_M, thesis.FLAPPER_DP_M)
    k_tip = design.k_flapper_from_point(thesis.FEA_FLAPPER_POINT_M / lever, X_FREE_SEC352,
                                        75.0, 170.0, thesis.K_APA_N_PER_M)
    assert k_tip < 0.5 * thesis.K_FLAPPER_N_PER_M
    # Inverse of flapper_displacement.
    x = design.flapper_displacement(X_FREE_SEC352, 75.0, 170.0, thesis.K_APA_N_PER_M, k170)
    assert x == pytest.approx(thesis.FEA_FLAPPER_POINT_M, rel=1e-12)
    with pytest.raises(ValueError):
        design.k_flapper_from_point(40 * UM, X_FREE_SEC352, 75.0, 170.0, thesis.K_APA_N_PER_M)


def test_drive_voltage_for_15um_both_readings():
    # Section 4.3: 15 um = 80 um x 1.264 x V/170 / (1.264 + 0.57) -> "V_ref ~= 45 V".
    k_f = 0.57e6  # Section 4.3 writes 0.57 here (0.58 in Section 3.5.2)
    v170 = design.drive_voltage_for_displacement(thesis.SPEC_STROKE_M, X_FREE_SEC352, 170.0,
                                                 thesis.K_APA_N_PER_M, k_f)
    v150 = design.drive_voltage_for_displacement(thesis.SPEC_STROKE_M, X_FREE_SEC352, 150.0,
                                                 thesis.K_APA_N_PER_M, k_f)
    # 46.2 V with the 170 V of the numbers: "about 45 V".
    assert v170 == pytest.approx(thesis.V_REF_15UM_V, abs=1.5)
    # 40.8 V with the V_ref/150 of the formula: the numbers were not done with it.
    assert thesis.V_REF_15UM_V - v150 > 4.0
    assert v170 / v150 == pytest.approx(170.0 / 150.0, rel=1e-12)
    x = design.flapper_displacement(X_FREE_SEC352, v170, 170.0, thesis.K_APA_N_PER_M, k_f)
    assert x == pytest.approx(thesis.SPEC_STROKE_M, rel=1e-12)
    # With K taken from the FEA point, the answer is that point scaled: 75 x 15/24.2 = 46.5 V.
    k_point = design.k_flapper_from_point(thesis.FEA_FLAPPER_POINT_M, X_FREE_SEC352, 75.0,
                                          170.0, thesis.K_APA_N_PER_M)
    v_point = design.drive_voltage_for_displacement(thesis.SPEC_STROKE_M, X_FREE_SEC352,
                                                    170.0, thesis.K_APA_N_PER_M, k_point)
    assert v_point == pytest.approx(75.0 * 15.0 / 24.2, rel=1e-12)
    # The defaults (Table 6's 82 um over 170 V, 0.58 N/um) give 45.4 V.
    fig = design.design_report()['figures']
    assert fig['v_for_spec_stroke_at_apa']['value'] == pytest.approx(thesis.V_REF_15UM_V,
                                                                     abs=0.5)


def test_flapper_coupling():
    # Section 3.5.2: 1.264/(1.264 + 0.58) = 0.6855.
    c = design.flapper_coupling(thesis.K_APA_N_PER_M, thesis.K_FLAPPER_N_PER_M)
    assert c == pytest.approx(1.264 / 1.844, rel=1e-12)
    assert design.flapper_coupling(1.0, 0.0) == 1.0  # no flapper: the whole free stroke


# --- Section 3.7 vs Table 11 --------------------------------------------------------

def test_mode_table11_versus_measured():
    # Table 11: m = 0.0038 kg on 50e6 N/m is an 18.3 kHz mode; Section 3.7 measured 1645 Hz.
    f11 = design.mode_frequency(thesis.T11_STIFFNESS_N_PER_M, thesis.T11_MASS_KG)
    assert f11 == pytest.approx(18.26e3, abs=10.0)
    assert f11 > 10.0 * thesis.ASSEMBLY_MODE_HZ
    # The mass that puts the measured mode on the loaded APA (K_APA + K_flapper): 17 g,
    # the order of the 10 g APA (Table 6) plus the flapper.
    k = thesis.K_APA_N_PER_M + thesis.K_FLAPPER_N_PER_M
    m = design.mass_for_mode(k, thesis.ASSEMBLY_MODE_HZ)
    assert design.mode_frequency(k, m) == pytest.approx(thesis.ASSEMBLY_MODE_HZ, rel=1e-12)
    assert thesis.APA_MASS_KG < m < 2.0 * thesis.APA_MASS_KG


# --- DesignParameters ---------------------------------------------------------------

def test_design_parameters_defaults_are_the_thesis():
    p = DesignParameters()
    assert p.k_apa == thesis.K_APA_N_PER_M
    assert p.k_flapper == thesis.K_FLAPPER_N_PER_M
    assert p.apa_free_stroke == thesis.APA_FREE_STROKE_M
    assert p.free_stroke_v_span == 170.0  # Section 3.5.2/4.3: the -20..150 V span
    assert p.mode_hz == thesis.ASSEMBLY_MODE_HZ
    assert math.degrees(p.alpha) == pytest.approx(12.0, abs=1e-12)  # no fillet given
    assert p.nozzle_gain == pytest.approx(82e-6 / 170.0 * 1.264 / 1.844 * 0.8, rel=1e-12)


def test_plant_defaults_follow_the_design():
    # The simulator's overlapping defaults come from this module, so they cannot drift.
    from piezo_flapper_ros.core.plant import PlantParams
    plant, d = PlantParams(), DesignParameters()
    assert plant.coupling == d.coupling
    assert plant.lever == d.lever
    assert (plant.v_min, plant.v_max, plant.mode_hz) == (d.v_min, d.v_max, d.mode_hz)


def test_from_mapping_plain_and_types():
    p = DesignParameters.from_mapping({'k_flapper': 1, 'mode_hz': 2000.0,
                                       'apa_envelope': [0.01, 0.02, 0.03]})
    assert p.k_flapper == 1.0 and isinstance(p.k_flapper, float)  # an int is a number
    assert p.apa_envelope == (0.01, 0.02, 0.03)
    assert DesignParameters.from_mapping(None) == DesignParameters()
    cases = [({'k_apa': 'stiff'}, 'k_apa'), ({'k_apa': True}, 'k_apa'),
             ({'n_layers': 200.0}, 'n_layers'), ({'apa_envelope': [1, 2]}, 'apa_envelope'),
             ({'no_such_key': 1.0}, 'no_such_key'), ({'k_apa': -1.0}, 'k_apa'),
             ({'v_min': 200.0}, 'v_min'), ({'flapper_point': 1e-3}, 'flapper_point'),
             ({'arm_angle_deg': 0.01}, 'arm_angle_deg')]
    for data, key in cases:
        with pytest.raises(ParameterError) as e:
            DesignParameters.from_mapping(data)
        assert e.value.key == key
        assert f"'{key}'" in str(e.value)
    with pytest.raises(ParameterError):
        DesignParameters.from_mapping([1, 2])


def test_from_mapping_ros2_layout():
    data = {'/**': {'ros__parameters': {'mode_hz': 900.0, 'use_sim_time': False}},
            'plant_simulator': {'ros__parameters': {'mode_hz': 1200.0, 'k_flapper': 0.4e6,
                                                    'laser_rate_hz': 1000.0}},
            'pi_controller': {'ros__parameters': {'k_apa': 1.0}}}
    p = DesignParameters.from_mapping(data)
    # The node's own entry beats the wildcard; other nodes and non-design keys are ignored.
    assert (p.mode_hz, p.k_flapper, p.k_apa) == (1200.0, 0.4e6, thesis.K_APA_N_PER_M)
    p = DesignParameters.from_mapping({'/sim/plant_simulator': {'ros__parameters': {
        'v_max': 100.0}}})
    assert p.v_max == 100.0
    with pytest.raises(ParameterError):
        DesignParameters.from_mapping({'pi_controller': {'ros__parameters': {'kp': 1.0}}})
    with pytest.raises(ParameterError) as e:
        DesignParameters.from_mapping({'plant_simulator': {'ros__parameters': {
            'mode_hz': 'fast'}}})
    assert e.value.key == 'mode_hz'


# --- design_report ------------------------------------------------------------------

def _check(report, name):
    return next(c for c in report['spec_checks'] + report['catalogue_checks']
                if c['name'] == name)


def test_report_defaults_pass_table5_with_margins():
    r = design.design_report()
    assert r['passed'] is True
    # Stroke: nozzle span over -20..150 V = lever x coupling x 82 um = 44.97 um vs 2 x 15 um.
    span = 0.8 * (1.264 / 1.844) * 82e-6
    stroke = _check(r, 'stroke')
    assert stroke['passed'] is True
    assert stroke['margin'] == pytest.approx(span - 2 * thesis.SPEC_STROKE_M, rel=1e-9)
    # Resonance: 1645 Hz (Section 3.7) vs 500 Hz.
    assert _check(r, 'resonance')['margin'] == pytest.approx(1645.0 - 500.0)
    # Envelope: 11.5 x 13 x 26.9 mm in 30 x 50 x 60 mm; tightest clearance 30 - 11.5 mm.
    assert _check(r, 'envelope')['margin'] == pytest.approx(0.0185, abs=1e-12)
    hys = _check(r, 'hysteresis')
    assert hys['passed'] is None and hys['value'] is None
    assert hys['status'] == design.HYSTERESIS_STATUS
    for c in r['catalogue_checks']:
        assert c['passed'] is True and c['margin'] > 0.0
    assert _check(r, 'force for the torque-motor moment')['margin'] == pytest.approx(105 - 9.4)


def test_report_failing_design_has_negative_margins():
    r = design.design_report(DesignParameters(mode_hz=400.0, k_flapper=5e6))
    assert r['passed'] is False
    assert _check(r, 'resonance')['margin'] == pytest.approx(-100.0)
    # A stiff flapper: 0.8 x 1.264/6.264 x 82 um = 13.2 um of span, short of 30 um.
    stroke = _check(r, 'stroke')
    assert stroke['passed'] is False
    assert stroke['margin'] == pytest.approx(0.8 * 1.264 / 6.264 * 82e-6 - 30e-6, rel=1e-9)


# --- design_check CLI ---------------------------------------------------------------

def test_cli_defaults_text(capsys):
    assert design_check.main([]) == 0
    out = capsys.readouterr().out
    assert 'PASS  stroke' in out and 'margin +14.97 um' in out  # 44.97 - 30 um
    assert 'PASS  resonance' in out and 'margin +1145 Hz' in out
    assert 'hysteresis: limit < 3 %, checked by the campaign' in out
    assert 'Result: all checks pass' in out


def test_cli_json_and_ros_args(capsys):
    assert design_check.main(['--json', '--ros-args', '-r', '__node:=x']) == 0
    report = json.loads(capsys.readouterr().out)
    assert report == json.loads(json.dumps(design.design_report()))
    assert report['figures']['equivalent_force']['value'] == pytest.approx(9.4)


def test_params_file_reads_exponents_as_ros2_does(tmp_path):
    # PyYAML alone (YAML 1.1) would read 0.4e6 as a string; ROS 2 reads it as a double.
    path = tmp_path / 'design.yaml'
    path.write_text('k_flapper: 0.4e6\nd33: 5.93e-10\nn_layers: 100\n')
    p = design_check.load_parameters(str(path))
    assert (p.k_flapper, p.d33, p.n_layers) == (0.4e6, 5.93e-10, 100)


def test_cli_params_file_failing_design(tmp_path, capsys):
    path = tmp_path / 'plant.yaml'
    path.write_text('plant_simulator:\n  ros__parameters:\n    mode_hz: 400.0\n'
                    '    seed: 3\n')
    assert design_check.main(['--params', str(path)]) == 1
    out = capsys.readouterr().out
    assert 'FAIL  resonance' in out and 'margin -100 Hz' in out


@pytest.mark.parametrize('text, needle', [
    ('k_apa: abc\n', "key 'k_apa': expected a number in N/m"),
    ('stroke_um: 15\n', "key 'stroke_um': unknown parameter"),
    ('n_layers: 1.5\n', "key 'n_layers': expected an integer"),
    ('k_apa: [1\n', 'not valid YAML'),
])
def test_cli_bad_params_one_line_exit_2(tmp_path, capsys, text, needle):
    path = tmp_path / 'bad.yaml'
    path.write_text(text)
    assert design_check.main(['--params', str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ''
    err = captured.err.strip()
    assert '\n' not in err and 'Traceback' not in err
    assert str(path) in err and needle in err


def test_cli_missing_file_and_bad_option(tmp_path, capsys):
    assert design_check.main(['--params', str(tmp_path / 'none.yaml')]) == 2
    assert 'cannot read' in capsys.readouterr().err
    assert design_check.main(['--bogus']) == 2
