"""Topic names and the named entries of each JointState topic the loop publishes.

Relative names resolve in a node's namespace (one actuator per namespace); /clock is the
lockstep plant's (remapped per actuator, docs/faults.md).
"""

from .run_time import RUN_TIME

MEASUREMENT = 'measurement'
REFERENCE = 'reference'
FEEDFORWARD = 'feedforward'
DRIVE = 'drive'
ANALYSIS = 'analysis'
DIAGNOSTICS = 'diagnostics'
APPLIED_DRIVE = 'applied_drive'
COMPENSATOR_ESTIMATE = 'compensator_estimate'
CLOCK = '/clock'

# `measurement` entries (position: m, m, 1 on charge drive, s since the run's first sample;
# effort: the stack voltage in every entry).
MEASUREMENT_NAMES = ('strain_gauge', 'laser', 'charge_drive', RUN_TIME)
# The hardware bridge's `measurement`: no charge drive behind it.
BRIDGE_MEASUREMENT_NAMES = ('strain_gauge', 'laser', RUN_TIME)
# `applied_drive` entries, one message per control interval [t_j, t_j+1), stamped t_j:
# drive (effort: V in force; position: t_j minus the stamp of the sample it answers, s; nan
# for the safe voltage, or the 0 V before any drive) and sample (position: 1 when the sample
# stamped t_j was published, 0 when a late tick skipped it).
APPLIED_NAMES = ('drive', 'sample')
# `analysis` entries, one per figure of a cycle (position: percent for *_percent, metres
# for the rest).
ANALYSIS_FIGURES = ('cycle', 'hysteresis_percent', 'hysteresis_input_axis_percent',
                    'max_tracking_error', 'rms_tracking_error', 'peak_to_peak',
                    'hysteresis_thesis_percent')
# `compensator_estimate` entries (position: the adaptive estimate, SI units).
ESTIMATE_ENTRIES = ('bouc_wen_A', 'bouc_wen_B', 'bouc_wen_C', 'bouc_wen_d')
