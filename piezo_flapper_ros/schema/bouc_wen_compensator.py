"""bouc_wen_compensator's parameters, and the compensator's settings built from them.

The Bouc-Wen set to invert (plant_simulator's specs, the compensator's own values), the
stroke gain, the preview and the adaptive settings.
"""

from dataclasses import replace

from ..core.adaptive import settings_for_plant
from ..core.bouc_wen import BoucWenParams
from ..core.plant import PlantParams
from ..core import thesis
from .params import Param
from .plant_simulator import MODEL_SPECS
from .timing import STAMP_LEAD_S

_P = PlantParams()
# Noise and lag of the default plant at the default 10 kHz lockstep rate.
_AS = settings_for_plant(_P, 10000.0)
_MODEL = {s.name: s for s in MODEL_SPECS}

SPECS = [_MODEL[n] for n in ('bouc_wen_A', 'bouc_wen_B', 'bouc_wen_C', 'bouc_wen_d',
                             'bouc_wen_n', 'v_min', 'v_max')] + [
    Param('stroke_gain', _P.stroke_gain, 'Flapper-point metres per metre of free stroke '
          '(coupling x lever)', 'm/m', 'Section 3.5.2 x Table 13: 0.685 x 0.8', min=1e-3,
          max=10.0),
    # Beyond the thesis (issue 10): preview of one hold period, online re-identification.
    Param('lead_periods', 0.0, 'Invert the reference this many control periods ahead '
          '(quadratic prediction from its last three samples; 1 cancels the hold of the '
          'drive over one period; 0: the thesis\'s compensator)', 'control periods',
          'core/compensator.py ReferencePreview', min=0.0, max=3.0),
    Param('adaptive', False, 'Re-identify A, B, C online from the measurement (recursive '
          'least squares; the bouc_wen_* parameters are the seed)', '', 'core/adaptive.py'),
    Param('adaptive_frozen', False, 'Hold the adaptive estimate where it is', '', ''),
    Param('adaptive_reset_epoch', 0, 'Change this to return the estimate to the seed', '', '',
          min=0, max=2**31 - 1),
    Param('adaptive_feedback', 'strain_gauge', 'Measurement the estimator reads', '',
          'the PI feedback, Section 3.6', choices=('strain_gauge', 'laser')),
    Param('adaptive_margin', _AS.margin, 'Invertibility margin kept at every update: '
          'd - 2AB/(B+C) >= margin*d', '1', 'core/adaptive.py', min=1e-3, max=0.9),
    Param('adaptive_block_v', _AS.block_v, 'Net voltage travel that closes one regression '
          'row (the excitation check)', 'V', 'core/adaptive.py', min=0.01, max=170.0),
    Param('adaptive_memory_v', _AS.memory_v, 'Net voltage travel over which old rows fade '
          'to 1/e (forgetting)', 'V', 'one 0-150 V stroke, core/adaptive.py', min=1.0,
          max=1e6),
    Param('adaptive_noise_m', _AS.noise_m, 'Noise of the measured stroke, 1 sigma (row '
          'weighting)', 'm', 'strain-gauge noise / stroke_gain, Section 3.7', min=1e-12,
          max=1e-5),
    Param('adaptive_lag_s', _AS.lag_s, 'Delay of the sampled displacement behind the '
          'sampled voltage, compensated in the rows', 's',
          'mode 2 zeta/omega_n less the amplifier lead, at 10 kHz, core/adaptive.py',
          min=0.0, max=0.01),
    Param('adaptive_charge_factor', thesis.CHARGE_HYSTERESIS_RATIO, 'Seed of the '
          'charge-drive estimate: the seed\'s A times this (charge drive narrows the loop); '
          'the estimate in use follows the charge_drive entry of each measurement', '1',
          'Table 17 at 10 Hz over Table 15 at 1 Hz, 0.8 / 14.97', min=1e-3,
          max=1.0, read_only=True),
    Param('adaptive_delay_steps', 2, 'The feedforward for step j uses the measurements up to '
          'step j minus this (>= the reference lookahead keeps the pipeline full)', '',
          'reference_generator.lookahead_steps', min=0, max=100, read_only=True),
    Param('max_stamp_lead_s', STAMP_LEAD_S, "A reference stamped more than this ahead of the "
          "plant's time as this node knows it is refused (pi_controller's parameter)", 's',
          'docs/faults.md, "Stamps ahead of the plant"', min=1e-4, max=1.0, read_only=True),
]

SETTING_NAMES = {'adaptive_margin': 'margin', 'adaptive_block_v': 'block_v',
                 'adaptive_memory_v': 'memory_v', 'adaptive_noise_m': 'noise_m',
                 'adaptive_lag_s': 'lag_s'}
BW_NAMES = ('bouc_wen_A', 'bouc_wen_B', 'bouc_wen_C', 'bouc_wen_d', 'bouc_wen_n')


def compensator_params(values):
    return BoucWenParams(values['bouc_wen_A'], values['bouc_wen_B'], values['bouc_wen_C'],
                         values['bouc_wen_d'], values['bouc_wen_n'])


def adaptive_settings(values):
    return replace(_AS, **{field: values[name] for name, field in SETTING_NAMES.items()})
