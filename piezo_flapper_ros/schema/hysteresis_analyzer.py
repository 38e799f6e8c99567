"""hysteresis_analyzer's parameters (the offline analysis's defaults too, bag/settings.py)."""

from ..core import thesis
from .params import Param

SPECS = [
    Param('period_s', 1.0, 'Reference period: one analysis per period', 's',
          'Table 16: 1/f', min=1e-5, max=1e6, read_only=True),
    Param('start_s', 0.0, "Plant time cycle 0 starts at (the reference_generator's start_s)",
          's', '', min=0.0, max=1e5, read_only=True),
    Param('input_signal', 'reference', 'Input axis of the loop', '', 'Section 4.3',
          choices=('reference', 'drive', 'piezo_voltage'), read_only=True),
    Param('output_signal', 'laser', 'Output axis of the loop', '',
          'Section 4.3: the laser on the flapper', choices=('laser', 'strain_gauge'),
          read_only=True),
    Param('sample_rate_hz', thesis.LASER_RATE_HZ, 'Analyse the samples on this grid only (0: '
          'every step): the laser is sampled and held at its own rate', 'Hz',
          'Section 1.4: laser at 1000 Hz for the position tests', min=0.0, max=1e6,
          read_only=True),
    Param('hysteresis_limit_percent', thesis.SPEC_HYSTERESIS_PERCENT, 'Hysteresis limit',
          '%', 'Table 5: < 3 %', min=0.0, max=100.0),
    Param('tracking_limit_m', 0.0, 'Max tracking error limit (0: not checked)', 'm', '',
          min=0.0, max=1e-3),
    Param('stroke_limit_m', 2.0 * thesis.SPEC_STROKE_M, 'Largest peak-to-peak stroke allowed',
          'm', 'Table 5: +-15 um', min=0.0, max=1e-3),
    Param('warn_period_s', 5.0, 'Log a cycle over a limit at most this often, wall time, with '
          'the count since the last line (0: never; the WARN status goes on `diagnostics` '
          'for every such cycle either way)', 's', '', min=0.0, max=3600.0),
]
