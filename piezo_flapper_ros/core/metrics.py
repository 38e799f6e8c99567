"""Performance metrics shared by the online analyzer node and the offline bag analysis.

numpy arrays in, plain floats / dicts / dataclasses out. Definitions follow the thesis:

- Hysteresis (Section 4.3 worked example, (9.823 - 9.593) um / 19 um = 1.2 %): the largest
  vertical gap between the ascending and the descending branch of the y-x loop, as % of the
  output range. Branches are told apart by the direction of the input x, which must be the
  clean signal (reference or commanded voltage); y may be noisy. The input-axis reading of
  servovalve datasheets (largest horizontal gap, % of the input range) is given as well.
  The thesis's own reading, on raw samples at the mid input level only
  (hysteresis_mid_gap_percent), is given beside them (docs/bags.md).
- Per-cycle values are averaged over the inner cycles (Section 4.3: "the first and the last
  data is not used ... averaging is used with 5 cycle data").
- Step metrics against Table 7, frequency response by the H1 estimator (Section 4.4 chirp).

One namespace for the modules that hold them: comparisons (tracking errors, spec rows,
inner means), hysteresis, cycles (per-cycle figures, CycleAnalyzer), step_response and
frequency_response.
"""

from .comparisons import (finite_pairs, inner_mean, model_difference_percent, spec_check,
                          tracking_errors)
from .cycles import (analyze_cycles, CycleAnalyzer, CycleResult, hysteresis_per_cycle,
                     reference_held, split_cycles)
from .frequency_response import (bandwidth_3db_hz, DB_3, frequency_response,
                                 phase_crossing_hz, phase_deg, resonance_hz)
from .hysteresis import (branch_masks, hysteresis_input_axis_percent,
                         hysteresis_mid_gap_percent, hysteresis_percent, MIN_BINS,
                         NOISE_FLOOR, SAMPLES_PER_BIN)
from .step_response import step_info

__all__ = ['analyze_cycles', 'bandwidth_3db_hz', 'branch_masks', 'CycleAnalyzer',
           'CycleResult', 'DB_3', 'finite_pairs', 'frequency_response',
           'hysteresis_input_axis_percent', 'hysteresis_mid_gap_percent',
           'hysteresis_per_cycle', 'hysteresis_percent', 'inner_mean', 'MIN_BINS',
           'model_difference_percent', 'NOISE_FLOOR', 'phase_crossing_hz', 'phase_deg',
           'reference_held', 'resonance_hz', 'SAMPLES_PER_BIN', 'spec_check',
           'split_cycles', 'step_info', 'tracking_errors']
