"""PI gains and anti-windup time constant for an identified model, against Table 7.

The tune tool (cli/tune.py) is its command line.
"""

import math

from ..core.plant import MODEL_TERMS, thesis_model
from ..schema.params_file import node_key
from .identify import IdentifyError, read_parameter_file


def load_model(path):
    """Read PlantParams from a parameter file's plant_simulator section (else defaults).

    The model is what the file holds: assembly terms (issue 18) it does not set are
    neutral (plant.MODEL_TERMS), since an identified model has none beyond its fit.
    Without a file: the thesis's model (plant.thesis_model()).
    """
    from ..schema.plant_simulator import plant_params_from
    if path is None:
        return thesis_model()
    nodes = read_parameter_file(path)
    if 'plant_simulator' not in nodes:
        raise IdentifyError(f'{path}: no plant_simulator section')
    plant = plant_params_from(dict(MODEL_TERMS, **nodes['plant_simulator']))
    bad = plant.problems()
    if bad:
        raise IdentifyError(f'{path}: ' + '; '.join(bad))
    return plant


def gains_data(gains, namespace=''):
    """Return the gains file as a dict: the live-settable PI parameters."""
    return {node_key('pi_controller', namespace): {'ros__parameters': {
        'kp': float(gains.kp), 'ki': float(gains.ki), 'antiwindup': gains.antiwindup,
        'tracking_time_constant': float(gains.tracking_time_constant),
        'u_min': float(gains.u_min), 'u_max': float(gains.u_max)}}}


_UNITS = {'rise_time_s': (1e3, 'ms'), 'settling_time_s': (1e3, 'ms'),
          'overshoot_percent': (1.0, '%'), 'undershoot_percent': (1.0, '%'),
          'bandwidth_hz': (1.0, 'Hz'), 'phase_margin_deg': (1.0, 'deg'),
          'gain_margin_db': (1.0, 'dB'), 'amplifier_slew': (1e-6, 'V/us'),
          'stable': (1.0, '|pole|')}


def _value(name, v):
    scale, unit = _UNITS.get(name, (1.0, ''))
    if isinstance(v, (list, tuple)):
        return '[' + ', '.join(f'{q:.4g}' for q in v) + '] V'
    return f'{v * scale:.4g} {unit}' if math.isfinite(v) else 'n/a'


def report_lines(result):
    """Human-readable lines of a TuningResult."""
    g = result.gains
    lines = [f'PI tuned at {result.rate_hz:g} Hz, mode {result.mode}, '
             f'{result.evaluations} candidate gain sets judged:',
             f'  kp = {g.kp:.6g} V/m ({g.kp * 1e-6:.4g} V/um), ki = {g.ki:.6g} V/(m s) '
             f'({g.ki * 1e-6:.4g} V/(um s))',
             f'  anti-windup {g.antiwindup}, tracking time constant '
             f'{g.tracking_time_constant * 1e6:.4g} us; drive limits {g.u_min:g} .. {g.u_max:g} V',
             f'  step {result.test.amplitude * 1e6:g} um at {result.test.t_step * 1e3:g} ms '
             '(nonlinear model, true nozzle position between and at the samples):']
    for name, c in result.evaluation.constraints.items():
        lim = _value(name, c['limit'])
        slack = c['slack']
        margin = f'{100.0 * slack:+.3g} %' if math.isfinite(slack) else 'met'
        lines.append(f"    {name:<20} {_value(name, c['value']):>22}  limit {c['kind']} "
                     f"{lim:<16} margin {margin:>9}  {'ok' if c['passed'] else 'FAIL'}")
    for key, q in result.evaluation.linear.items():
        lines.append(f'  linear loop at slope {q.slope * 1e6:.4g} um/V ({key}): crossover '
                     f'{q.crossover_hz:.4g} Hz, PM {q.phase_margin_deg:.3g} deg, GM '
                     f'{q.gain_margin_db:.3g} dB, bandwidth -3 dB {q.bandwidth_3db_hz:.4g} Hz, '
                     f'-90 deg {q.bandwidth_90deg_hz:.4g} Hz')
    s = result.evaluation.step.get('sampled')
    if s:
        lines.append(f"  at the control instants only (what a recorded run shows): rise "
                     f"{s['rise_time_s'] * 1e3:.4g} ms, settling {s['settling_time_s'] * 1e3:.4g}"
                     f" ms, overshoot {s['overshoot_percent']:.3g} %, undershoot "
                     f"{s['undershoot_percent']:.3g} %")
    lines.append(('OK: ' if result.feasible else 'NOT MET: ') + result.message)
    return lines
