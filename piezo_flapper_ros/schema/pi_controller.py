"""pi_controller's parameters, the gains built from them and the real-time gains."""

from ..core import thesis
from ..core.loop import MODES
from ..core.pi import ANTIWINDUP, PIGains
from .params import Param
from .timing import STAMP_LEAD_S

_G = PIGains()

FEEDFORWARD_MODES = ('feedforward', 'pi_feedforward')

SPECS = [
    Param('mode', 'pi_feedforward', 'Operating mode', '', 'Section 4.3, Fig. 41',
          choices=MODES),
    Param('feedback', 'strain_gauge', 'Measurement the PI closes the loop on', '',
          'Section 3.7: the strain gauge on the APA', choices=('strain_gauge', 'laser')),
    Param('kp', _G.kp, 'Proportional gain', 'V/m', 'tuned on the model to Table 7, '
          'docs/model.md', min=0.0, max=1e9),
    Param('ki', _G.ki, 'Integral gain', 'V/(m s)', 'tuned on the model to Table 7, '
          'docs/model.md', min=0.0, max=1e13),
    Param('u_min', _G.u_min, 'Lowest drive (piezo) voltage', 'V', 'Section 3.6: -20 V',
          min=thesis.AMP_OUTPUT_MIN_V, max=thesis.AMP_OUTPUT_MAX_V),
    Param('u_max', _G.u_max, 'Highest drive (piezo) voltage', 'V', 'Section 3.6: +150 V',
          min=thesis.AMP_OUTPUT_MIN_V, max=thesis.AMP_OUTPUT_MAX_V),
    Param('antiwindup', _G.antiwindup, 'Anti-windup strategy', '',
          'control_toolbox strategies', choices=ANTIWINDUP),
    Param('tracking_time_constant', _G.tracking_time_constant,
          'Back-calculation time constant (0: kp/ki)', 's', 'control_toolbox', min=0.0,
          max=10.0),
    Param('control_rate_hz', 0.0, 'Nominal step rate, sets the first step dt (0: the '
          "plant's default, 10 kHz in simulated time, 1 kHz in real time)", 'Hz',
          'plant_simulator.control_rate', min=0.0, max=1e5, read_only=True),
    Param('max_sample_age_s', 0.05, 'Real time: skip, unanswered, a measurement older than '
          'this on arrival (0: answer every one; simulated time: never skipped)', 's',
          'plant command_timeout_s; docs/faults.md, "Parameters in detail"', min=0.0,
          max=10.0),
    Param('join_ramp_s', 0.2, 'A joining controller ramps its reference from the measured '
          'displacement to the true one over this time (0: at once)', 's',
          'docs/faults.md, "Parameters in detail"', min=0.0, max=10.0),
    Param('join_held_voltage', 'auto', 'Start from the voltage the stack holds (auto: in '
          'real time, and in simulated time above 1 mV)', '',
          'docs/faults.md, "Parameters in detail"', choices=('auto', 'always', 'never'),
          read_only=True),
    Param('max_stamp_lead_s', STAMP_LEAD_S, 'Refuse an input stamped more than this ahead '
          "of the plant's time as this node knows it (> the /clock period and lookahead)",
          's', 'docs/faults.md, "Stamps ahead of the plant"', min=1e-4, max=1.0,
          read_only=True),
    Param('pending_steps', 1024, 'Most steps held waiting for their reference or '
          'feedforward; beyond it the oldest is dropped (counted pending_dropped)', '',
          'docs/faults.md, "Stamps ahead of the plant"', min=16, max=100000, read_only=True),
]

# What the stack can do (reference_generator.REACH): a reference beyond it is refused as a
# fault, whoever published it; the loop would only wind up at the limit.
REACH_M = thesis.APA_FREE_STROKE_M
REACH_V = (thesis.AMP_OUTPUT_MIN_V, thesis.AMP_OUTPUT_MAX_V)

# Gains for the real-time loop at 1 kHz (the 10 kHz defaults are unstable there). Chosen
# on the linearised loop of core.tuning at 1 kHz with one extra period of delay, i.e. a
# command that missed its deadline: phase margin >= 46 deg and gain margin >= 6.2 dB at
# every operating slope (still stable with two periods); the Table 7 optimum at 1 kHz
# (kp 2.8e6, ki 3.15e9) keeps only 4 deg with one period. Without delay: 3.1 ms rise,
# no overshoot, 70 Hz bandwidth, ample for the 1 Hz tests (docs/performance.md).
# At 500 Hz, the rate the five-node graph sustains on a 2-core host, kp 5e5 and ki 5e8
# give phase margin >= 55 deg, gain margin >= 8.7 dB with one period of delay.
REALTIME_GAINS = {1000.0: {'kp': 1.0e6, 'ki': 1.5e9}, 500.0: {'kp': 5.0e5, 'ki': 5.0e8}}


def gains_from(values):
    return PIGains(values['kp'], values['ki'], values['u_min'], values['u_max'],
                   values['antiwindup'], values['tracking_time_constant'])
