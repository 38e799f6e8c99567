"""The thesis's analytic design model of the APA and flapper (Chapter 3, Section 4.3).

Each equation is one function with SI inputs and outputs (metres, volts, newtons, N/m,
radians, hertz, kilograms) and its equation number in the docstring; inverses are given
where a designer would want them. `DesignParameters` holds one APA + flapper design
(thesis defaults from `thesis`), and `design_report` turns it into the design figures and
the checks against Table 5 (specification) and Table 6 (APA60SM catalogue).

Where the thesis's own arithmetic disagrees with its equations, the functions follow
the equations; docs/design.md lists each reading and what it gives.
"""

from dataclasses import asdict, dataclass, field, fields
import math

from scipy.optimize import brentq

from . import thesis

# Agreement wanted between the analytic model and the Table 6 catalogue. The thesis calls
# its analytic stroke "very close" to the FEA's at 5.4 % apart (Section 3.4.2).
CATALOGUE_TOLERANCE = 0.10

HYSTERESIS_STATUS = 'checked by the campaign'


# --- Section 3.4.1: stack and amplifier ----------------------------------------------

def stack_stroke(n_layers, d33, v):
    """Return the free stroke of the piezo stack, x_p = n·d33·V (Eq. 3.4), in m."""
    return n_layers * d33 * v


def _radicand(l, alpha, x_p):  # noqa: E741
    s, c = math.sin(alpha), math.cos(alpha)
    return l * l * s * s - x_p * x_p - 2.0 * l * c * x_p


def amplification(l, alpha, x_p):  # noqa: E741 (l is the thesis's arm length)
    """Return the amplification A = x_a/x_p of the APA lever (Eq. 3.9, from Eq. 3.7-3.8).

    l is the arm length (m), alpha the arm angle from the horizontal (rad; pass α' of
    Eq. 3.10 to include the fillet), x_p the stack stroke (m). Eq. 3.8 is evaluated as
    x_a = (x_p² + 2·l·cos α·x_p)/(l·sin α + √(…)), the same root without the cancellation
    of l·sin α − √(…), so that x_p → 0 gives the small-signal limit A = cot α.
    Raises ValueError if the stroke flattens the arm past horizontal (√ of a negative).
    """
    r = _radicand(l, alpha, x_p)
    if -1e-12 * l * l < r < 0.0:
        r = 0.0  # rounding at the steepest angle the stroke allows
    if r < 0.0:
        raise ValueError(f'stroke {x_p:g} m flattens an arm of {l:g} m at '
                         f'{math.degrees(alpha):g} deg (Eq. 3.8 has no real root)')
    return (x_p + 2.0 * l * math.cos(alpha)) / (l * math.sin(alpha) + math.sqrt(r))


def arm_angle_for_amplification(l, a, x_p):  # noqa: E741
    """Return the arm angle (rad) whose Eq. 3.9 amplification at stroke x_p is a (inverse).

    A falls monotonically with the angle between the steepest angle the stroke allows,
    arccos(1 − x_p/l) (where the root of Eq. 3.8 vanishes), and 90°.
    """
    lo = math.acos(1.0 - x_p / l) if x_p > 0.0 else 0.0
    hi = 0.5 * math.pi
    # Keep off the ends: at lo the root is zero (fine) but at 0 rad cot α is infinite.
    lo = max(lo, 1e-12)

    def f(alpha):
        return amplification(l, alpha, x_p) - a

    if not f(hi) <= 0.0 <= f(lo):
        raise ValueError(f'no arm angle gives A = {a:g} at x_p = {x_p:g} m, l = {l:g} m '
                         f'(reachable {amplification(l, hi, x_p):.4g}'
                         f'..{amplification(l, lo, x_p):.4g})')
    return brentq(f, lo, hi, xtol=1e-14, rtol=1e-14)


def fillet_angle(alpha, l, r_f):  # noqa: E741
    """Return α', the arm angle corrected for the fillet radius r_f (Eq. 3.10), in rad.

    α' = α + atan(r_f·(cos α − sin α)/(l + r_f·(cos α + sin α))).
    """
    c, s = math.cos(alpha), math.sin(alpha)
    return alpha + math.atan(r_f * (c - s) / (l + r_f * (c + s)))


def fillet_radius_for_angle(alpha, alpha_prime, l):  # noqa: E741
    """Return the fillet radius r_f (m) that turns α into α' by Eq. 3.10 (inverse).

    Solving tan(α' − α) = r_f·(c − s)/(l + r_f·(c + s)) for r_f. Raises ValueError when
    no non-negative radius does it.
    """
    c, s = math.cos(alpha), math.sin(alpha)
    t = math.tan(alpha_prime - alpha)
    den = (c - s) - t * (c + s)
    r = l * t / den if den != 0.0 else math.inf
    if not (math.isfinite(r) and r >= 0.0):
        raise ValueError(f'no fillet radius turns {math.degrees(alpha):g} deg into '
                         f'{math.degrees(alpha_prime):g} deg (Eq. 3.10)')
    return r


def apa_stroke(a, x_p):
    """Return the APA output stroke x_a = A·x_p (Eq. 3.11), in m."""
    return a * x_p


def piezo_force(k_p, x_p):
    """Return the force of the stack, F_p = K_p·x_p (Eq. 3.12), in N."""
    return k_p * x_p


def mechanism_force(k_a, x_a):
    """Return the force of the amplifier, F_a = K_a·x_a (Eq. 3.13), in N.

    With x_a the free stroke this is the APA's blocked force (also Eq. 3.17).
    """
    return k_a * x_a


def efficiency(f_a, x_a, f_p, x_p):
    """Return the mechanism efficiency ℵ_m = F_a·x_a / (F_p·x_p) (Eq. 3.14), dimensionless."""
    return (f_a * x_a) / (f_p * x_p)


def stack_stiffness_for_efficiency(k_a, a, eta=1.0):
    """Return the stack stiffness K_p (N/m) giving efficiency eta (inverse of Eq. 3.14).

    With Eq. 3.11-3.13, Eq. 3.14 is K_a·A²/K_p, so K_p = K_a·A²/eta; eta = 1 is the
    least stiff stack the amplifier's stiffness and gain allow.
    """
    return k_a * a * a / eta


# --- Section 3.5.1: the torque motor's moment as a force -----------------------------

def equivalent_force(moment, d_p):
    """Return the APA force replacing the torque motor's moment, F = 3M/(2·d_p) (Eq. 3.21).

    From equating the tip deflections of the bending and the linear model,
    F·L³/(3EI) = M·L²/(2EI) with L = d_p.
    """
    return 1.5 * moment / d_p


def equivalent_moment(force, d_p):
    """Return the torque-motor moment a force at d_p replaces, M = 2·F·d_p/3 (Eq. 3.21)."""
    return 2.0 * force * d_p / 3.0


def lever_ratio(d_f, d_p):
    """Return d_f/d_p (Table 13): nozzle-point motion per unit motion at the APA attachment."""
    return d_f / d_p


# --- Section 3.5.2 and 4.3: APA loaded by the flapper --------------------------------

def flapper_coupling(k_apa, k_flapper):
    """Return K_APA/(K_APA + K_flapper) (Section 3.5.2): free stroke kept under the flapper."""
    return k_apa / (k_apa + k_flapper)


def flapper_displacement(x_free_full, v, v_full, k_apa, k_flapper):
    """Return the flapper displacement at voltage v (Section 3.5.2 / Eq. "3.12" of 4.3), m.

    x = x_free_full·(v/v_full)·K_APA/(K_APA + K_flapper), x_free_full being the APA free
    stroke over a voltage span v_full. The thesis writes v_full = 150 V in the formula and
    uses 170 V (the −20…150 V span) in its numbers; docs/design.md shows both.
    """
    return x_free_full * (v / v_full) * flapper_coupling(k_apa, k_flapper)


def k_flapper_from_point(x_flapper, x_free_full, v, v_full, k_apa):
    """Return the flapper stiffness (N/m) from one (voltage, displacement) point (inverse).

    Section 3.5.2: 24.2 µm at 75 V (FEA), 80 µm free stroke, 1.264 N/µm, 170 V → 0.58 N/µm.
    Raises ValueError unless 0 < x_flapper < the free stroke at v.
    """
    x_free = x_free_full * v / v_full
    if not 0.0 < x_flapper < x_free:
        raise ValueError(f'a flapper displacement of {x_flapper:g} m needs 0 < x < the free '
                         f'stroke {x_free:g} m at {v:g} V')
    return k_apa * (x_free / x_flapper - 1.0)


def drive_voltage_for_displacement(x_wanted, x_free_full, v_full, k_apa, k_flapper):
    """Return the voltage (V) for a wanted flapper displacement (Section 4.3, inverse).

    V = x_wanted·v_full·(K_APA + K_flapper)/(x_free_full·K_APA). Section 4.3: 15 µm with
    80 µm, 1.264 and 0.57 N/µm over 170 V gives 46.2 V, quoted as "≈ 45 V".
    """
    return x_wanted * v_full / (x_free_full * flapper_coupling(k_apa, k_flapper))


# --- Section 3.4.4 / 3.7: the assembly mode ------------------------------------------

def mode_frequency(k, m):
    """Return the undamped natural frequency sqrt(k/m)/(2π) (Eq. 3.20's denominator), Hz."""
    return math.sqrt(k / m) / (2.0 * math.pi)


def mass_for_mode(k, f):
    """Return the modal mass k/(2πf)² (kg) that puts the mode at f on stiffness k (inverse)."""
    w = 2.0 * math.pi * f
    return k / (w * w)


# --- One design ----------------------------------------------------------------------

class ParameterError(ValueError):
    """A design parameter that is unknown, of the wrong type or out of range."""

    def __init__(self, key, message):
        super().__init__(f"key '{key}': {message}" if key else message)
        self.key = key


def _p(default, unit, source, kind='float', **extra):
    meta = {'unit': unit, 'source': source, 'kind': kind}
    meta.update(extra)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class DesignParameters:
    """One APA + flapper design, SI units, thesis defaults (see docs/design.md)."""

    # Table 8: the stack.
    n_layers: int = _p(thesis.STACK_LAYERS, '', 'Table 8', kind='int')
    d33: float = _p(thesis.STACK_D33_M_PER_V, 'm/V', 'Table 8')
    # Table 9: the lever. The thesis gives α' directly and no fillet radius, so the
    # default fillet is 0 and α = α' = 12°.
    arm_length: float = _p(thesis.APA_ARM_LENGTH_M, 'm', 'Table 9')
    arm_angle_deg: float = _p(thesis.APA_ARM_ANGLE_DEG, 'deg', 'Table 9 (alpha)')
    fillet_radius: float = _p(0.0, 'm', 'Eq. 3.10 (not given)', minimum=0.0)
    # Not in the thesis: without it the report gives the stiffness Eq. 3.14 needs for 100 %.
    stack_stiffness: float = _p(None, 'N/m', 'Eq. 3.12 (not given)', kind='optional')
    # Section 3.5.2/4.3's APA stiffness (Table 6 says 1.287 N/um; checked against it).
    k_apa: float = _p(thesis.K_APA_N_PER_M, 'N/m', 'Section 3.5.2')
    # Table 6's free stroke, specified for the amplifier's whole -20..150 V span.
    apa_free_stroke: float = _p(thesis.APA_FREE_STROKE_M, 'm', 'Table 6')
    free_stroke_v_span: float = _p(thesis.AMP_OUTPUT_MAX_V - thesis.AMP_OUTPUT_MIN_V, 'V',
                                   'Section 3.5.2 (170 V)')
    k_flapper: float = _p(thesis.K_FLAPPER_N_PER_M, 'N/m', 'Section 3.5.2')
    flapper_point: float = _p(thesis.FEA_FLAPPER_POINT_M, 'm', 'Section 3.5.2 (FEA)')
    flapper_point_v: float = _p(thesis.FEA_FLAPPER_POINT_V, 'V', 'Section 3.5.2 (FEA)')
    d_p: float = _p(thesis.FLAPPER_DP_M, 'm', 'Table 13')
    d_f: float = _p(thesis.FLAPPER_DF_M, 'm', 'Table 13')
    torque_motor_moment: float = _p(thesis.TORQUE_MOTOR_MOMENT_NM, 'N m', 'Table 13')
    v_min: float = _p(thesis.AMP_OUTPUT_MIN_V, 'V', 'Section 3.6', minimum=None)
    v_max: float = _p(thesis.AMP_OUTPUT_MAX_V, 'V', 'Section 3.6')
    # Section 3.7's measured mode, not Table 11's k/m (18 kHz; docs/design.md).
    mode_hz: float = _p(thesis.ASSEMBLY_MODE_HZ, 'Hz', 'Section 3.7')
    apa_envelope: tuple = _p(tuple(thesis.APA_ENVELOPE_M), 'm', 'Table 6', kind='triple')

    def __post_init__(self):
        bad = self.problems()
        if bad:
            raise ParameterError(bad[0][0], bad[0][1])

    @property
    def alpha(self):
        """Return the arm angle α' used in Eq. 3.9 (Eq. 3.10 applied), in rad."""
        return fillet_angle(math.radians(self.arm_angle_deg), self.arm_length,
                            self.fillet_radius)

    @property
    def coupling(self):
        """Return K_APA/(K_APA + K_flapper) (Section 3.5.2)."""
        return flapper_coupling(self.k_apa, self.k_flapper)

    @property
    def lever(self):
        """Return d_f/d_p (Table 13)."""
        return lever_ratio(self.d_f, self.d_p)

    @property
    def nozzle_gain(self):
        """Return the static nozzle-point displacement per volt (m/V): stroke·coupling·lever."""
        return self.apa_free_stroke / self.free_stroke_v_span * self.coupling * self.lever

    def problems(self):
        """Return (key, reason) for every unusable value (empty when fine)."""
        out = []
        for f in fields(self):
            v = getattr(self, f.name)
            kind = f.metadata['kind']
            if kind == 'optional' and v is None:
                continue
            if kind == 'triple':
                if not all(math.isfinite(x) and x > 0.0 for x in v):
                    out.append((f.name, 'expected three positive lengths in m'))
                continue
            if not math.isfinite(v):
                out.append((f.name, 'must be finite'))
                continue
            minimum = f.metadata.get('minimum', 'positive')
            if minimum == 'positive' and not v > 0.0:
                out.append((f.name, f'must be > 0 {f.metadata["unit"]}'.rstrip()))
            elif isinstance(minimum, float) and not v >= minimum:
                out.append((f.name, f'must be >= {minimum:g} {f.metadata["unit"]}'.rstrip()))
        if out:
            return out
        if not 0.0 < self.arm_angle_deg < 90.0:
            out.append(('arm_angle_deg', 'must be between 0 and 90 deg'))
        if not self.v_min < self.v_max:
            out.append(('v_min', f'must be below v_max ({self.v_min:g} >= {self.v_max:g} V)'))
        if out:
            return out
        x_p = stack_stroke(self.n_layers, self.d33, self.v_max)
        if _radicand(self.arm_length, self.alpha, x_p) < 0.0:
            out.append(('arm_angle_deg', f'too flat for a stack stroke of {x_p:g} m on an arm '
                        f'of {self.arm_length:g} m (Eq. 3.8 has no real root)'))
            return out
        x_free = self.apa_free_stroke * self.flapper_point_v / self.free_stroke_v_span
        if not self.flapper_point < x_free:
            out.append(('flapper_point', f'must be below the free stroke at flapper_point_v '
                        f'({x_free:g} m)'))
        return out

    @classmethod
    def field_names(cls):
        """Return the names a parameter file may set."""
        return [f.name for f in fields(cls)]

    @classmethod
    def from_mapping(cls, data):
        """Build a design from a plain mapping of field names, or a ROS 2 parameter layout.

        ROS 2 layout: {node: {'ros__parameters': {...}}}; the 'plant_simulator' node's
        keys (and a '/**' wildcard's, which it overrides) that are field names are taken
        and the node's other parameters ignored. In a plain mapping every key must be a
        field. Raises ParameterError naming the key and what was expected.
        """
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ParameterError(None, 'expected a mapping of parameter names, got '
                                 f'{type(data).__name__}')
        if any(isinstance(v, dict) and 'ros__parameters' in v for v in data.values()):
            data = _plant_node_parameters(data, set(cls.field_names()))
        kinds = {f.name: f.metadata for f in fields(cls)}
        values = {}
        for key, value in data.items():
            if key not in kinds:
                raise ParameterError(key, 'unknown parameter (expected one of: '
                                     + ', '.join(kinds) + ')')
            values[key] = _convert(key, value, kinds[key])
        return cls(**values)

    def to_dict(self):
        """Return the parameters as plain JSON-ready values (SI)."""
        d = asdict(self)
        d['apa_envelope'] = list(self.apa_envelope)
        return d


def _plant_node_parameters(data, names):
    wildcard, plant = None, None
    for node, body in data.items():
        if not (isinstance(body, dict) and 'ros__parameters' in body):
            continue
        params = body['ros__parameters']
        if not isinstance(params, dict):
            raise ParameterError(f'{node}.ros__parameters', 'expected a mapping')
        node_name = str(node).rstrip('/').split('/')[-1]
        if node_name == '**':
            wildcard = params
        elif node_name == 'plant_simulator':
            plant = params
    if wildcard is None and plant is None:
        raise ParameterError(None, "ROS 2 parameter file without a 'plant_simulator' "
                             "(or '/**') node")
    # As in ROS 2, the node's own entry wins over the wildcard.
    merged = {**(wildcard or {}), **(plant or {})}
    return {k: v for k, v in merged.items() if k in names}


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _convert(key, value, meta):
    kind, unit = meta['kind'], meta['unit']
    unit_txt = f' in {unit}' if unit else ''
    got = f'got {value!r} ({type(value).__name__})'
    if kind == 'int':
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ParameterError(key, f'expected an integer, {got}')
    if kind == 'triple':
        if isinstance(value, (list, tuple)) and len(value) == 3 and all(map(_is_number, value)):
            return tuple(float(x) for x in value)
        raise ParameterError(key, f'expected a list of three numbers{unit_txt}, {got}')
    if kind == 'optional' and value is None:
        return None
    if _is_number(value):
        return float(value)
    raise ParameterError(key, f'expected a number{unit_txt}, {got}')


# --- Figures and checks --------------------------------------------------------------

def _figure(value, unit, source):
    return {'value': value, 'unit': unit, 'source': source}


def _check(name, source, relation, limit, value, unit, passed, margin, note=''):
    status = HYSTERESIS_STATUS if passed is None else ('pass' if passed else 'fail')
    return {'name': name, 'source': source, 'relation': relation, 'limit': limit,
            'value': value, 'unit': unit, 'passed': passed, 'margin': margin,
            'status': status, 'note': note}


def _agreement(name, source, value, reference, unit):
    lo, hi = reference * (1.0 - CATALOGUE_TOLERANCE), reference * (1.0 + CATALOGUE_TOLERANCE)
    return _check(name, source, 'within', [lo, hi], value, unit, lo <= value <= hi,
                  min(value - lo, hi - value),
                  f'{100.0 * (value / reference - 1.0):+.1f} % from the catalogue '
                  f'(+-{100.0 * CATALOGUE_TOLERANCE:.0f} % allowed)')


def design_report(params=None):
    """Return the design figures and the Table 5 / Table 6 checks of one design.

    {'parameters': {...}, 'figures': {name: {value, unit, source}},
     'spec_checks': [...], 'catalogue_checks': [...], 'passed': bool}; each check has
    name, source, relation ('>=', '>', '<', 'within', 'inside'), limit (a bound, a
    [low, high] band or, for the envelope, a box), value, unit, passed (None when not
    decided here), margin (how far inside the limit, in the check's unit; negative when
    failing), status and note.
    """
    p = params or DesignParameters()
    x_p = stack_stroke(p.n_layers, p.d33, p.v_max)
    x_p_span = stack_stroke(p.n_layers, p.d33, p.v_max - p.v_min)
    a = amplification(p.arm_length, p.alpha, x_p)
    x_a = apa_stroke(a, x_p)
    f_block = mechanism_force(p.k_apa, x_a)
    f_eq = equivalent_force(p.torque_motor_moment, p.d_p)
    gain = p.nozzle_gain
    x_lo, x_hi = gain * p.v_min, gain * p.v_max
    span = x_hi - x_lo
    k_total = p.k_apa + p.k_flapper
    fig = {
        'stack_stroke': _figure(x_p, 'm', 'Eq. 3.4 at v_max'),
        'stack_stroke_full_span': _figure(x_p_span, 'm', 'Eq. 3.4 over v_min..v_max'),
        'arm_angle_effective': _figure(math.degrees(p.alpha), 'deg', 'Eq. 3.10'),
        'amplification': _figure(a, '', 'Eq. 3.9 at the stack stroke'),
        'apa_stroke': _figure(x_a, 'm', 'Eq. 3.11 at v_max'),
        'apa_blocked_force': _figure(f_block, 'N', 'Eq. 3.13 (K_a x_a)'),
        'equivalent_force': _figure(f_eq, 'N', 'Eq. 3.21'),
        'lever_ratio': _figure(p.lever, '', 'Table 13 (d_f/d_p)'),
        'flapper_coupling': _figure(p.coupling, '', 'Section 3.5.2'),
        'flapper_point_model': _figure(
            flapper_displacement(p.apa_free_stroke, p.flapper_point_v, p.free_stroke_v_span,
                                 p.k_apa, p.k_flapper), 'm',
            'Section 3.5.2 at flapper_point_v (FEA: flapper_point)'),
        'k_flapper_from_fea_point': _figure(
            k_flapper_from_point(p.flapper_point, p.apa_free_stroke, p.flapper_point_v,
                                 p.free_stroke_v_span, p.k_apa), 'N/m',
            'Section 3.5.2 inverse with these parameters'),
        'nozzle_gain': _figure(gain, 'm/V', 'free stroke/span x coupling x lever'),
        'nozzle_stroke_min': _figure(x_lo, 'm', 'at v_min'),
        'nozzle_stroke_max': _figure(x_hi, 'm', 'at v_max'),
        'v_for_spec_stroke_at_apa': _figure(
            drive_voltage_for_displacement(thesis.SPEC_STROKE_M, p.apa_free_stroke,
                                           p.free_stroke_v_span, p.k_apa, p.k_flapper), 'V',
            'Section 4.3 (15 um, no lever, as the thesis)'),
        'v_for_spec_stroke_at_nozzle': _figure(
            drive_voltage_for_displacement(thesis.SPEC_STROKE_M / p.lever, p.apa_free_stroke,
                                           p.free_stroke_v_span, p.k_apa, p.k_flapper), 'V',
            'Section 4.3 (15 um at the nozzle point, lever applied)'),
        'mode_hz': _figure(p.mode_hz, 'Hz', 'parameter (Section 3.7)'),
        'modal_mass': _figure(mass_for_mode(k_total, p.mode_hz), 'kg',
                              'mass for mode_hz on K_APA + K_flapper'),
    }
    if p.stack_stiffness is None:
        fig['stack_stiffness_for_full_efficiency'] = _figure(
            stack_stiffness_for_efficiency(p.k_apa, a), 'N/m', 'Eq. 3.14 inverse, eta = 1')
    else:
        f_p = piezo_force(p.stack_stiffness, x_p)
        fig['piezo_force'] = _figure(f_p, 'N', 'Eq. 3.12')
        fig['efficiency'] = _figure(efficiency(f_block, x_a, f_p, x_p), '', 'Eq. 3.14')

    need = 2.0 * thesis.SPEC_STROKE_M
    env_lim = sorted(thesis.SPEC_ENVELOPE_M)
    env = sorted(p.apa_envelope)
    clearance = min(lim - d for lim, d in zip(env_lim, env))
    spec = [
        _check('stroke', 'Table 5', '>=', need, span, 'm', span >= need, span - need,
               f'nozzle-point range {1e6 * x_lo:.2f}..{1e6 * x_hi:.2f} um over '
               f'{p.v_min:g}..{p.v_max:g} V must hold +-{1e6 * thesis.SPEC_STROKE_M:g} um'),
        _check('hysteresis', 'Table 5', '<', thesis.SPEC_HYSTERESIS_PERCENT, None, '%', None, None,
               'closed-loop hysteresis needs the Bouc-Wen plant and the controller '
               '(Tables 16/17)'),
        _check('resonance', 'Table 5', '>', thesis.SPEC_RESONANCE_HZ, p.mode_hz, 'Hz',
               p.mode_hz > thesis.SPEC_RESONANCE_HZ, p.mode_hz - thesis.SPEC_RESONANCE_HZ,
               'assembled fundamental mode (mode_hz)'),
        _check('envelope', 'Table 5', 'inside', list(thesis.SPEC_ENVELOPE_M),
               list(p.apa_envelope), 'm',
               clearance > 0.0, clearance,
               'APA box in its best orientation; margin is the smallest clearance'),
    ]
    cat = [
        _agreement('free stroke', 'Table 6', x_a, thesis.APA_FREE_STROKE_M, 'm'),
        _agreement('blocked force', 'Table 6', f_block, thesis.APA_MAX_FORCE_N, 'N'),
        _agreement('stiffness', 'Table 6', p.k_apa, thesis.APA_STIFFNESS_N_PER_M, 'N/m'),
        _check('force for the torque-motor moment', 'Table 6 / Eq. 3.21', '<',
               thesis.APA_MAX_FORCE_N, f_eq, 'N', f_eq < thesis.APA_MAX_FORCE_N,
               thesis.APA_MAX_FORCE_N - f_eq, 'equivalent force below the maximum force'),
    ]
    decided = [c['passed'] for c in spec + cat if c['passed'] is not None]
    return {'parameters': p.to_dict(), 'figures': fig, 'spec_checks': spec,
            'catalogue_checks': cat, 'passed': all(decided)}
