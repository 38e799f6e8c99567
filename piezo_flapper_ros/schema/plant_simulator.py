"""plant_simulator's parameters, and PlantParams built from them.

The plant model's specs (shared with target_emulator and the compensator's seed) and the
run's (time mode, rates, watchdog).
"""

from dataclasses import fields, replace

from ..core.bouc_wen import BoucWenParams
from ..core.drive_select import DriveSelectParams
from ..core.plant import AMPLIFIER_MODES, PlantParams
from ..core.rate_dependent import RateLaw
from .params import Param
from .timing import LOCKSTEP_RATE_HZ, REALTIME_RATE_HZ

_D = PlantParams()
_BW = BoucWenParams()
_RL = _D.rate_law
_DS = _D.drive_select
# Nested settings, flattened into parameters as <prefix>_<field>.
_NESTED = {'rate_law': RateLaw, 'drive_select': DriveSelectParams}

# Plant model parameters: names are PlantParams fields (bouc_wen_* for the hysteresis).
MODEL_SPECS = [
    Param('bouc_wen_A', _BW.A, 'Bouc-Wen loop-width parameter A', 'm/V',
          'Table 12 (0.2023 um/V)', min=1e-12, max=1e-5),
    Param('bouc_wen_B', _BW.B, 'Bouc-Wen parameter B (beta)', '1/V', 'Table 12', min=0.0,
          max=10.0),
    Param('bouc_wen_C', _BW.C, 'Bouc-Wen parameter C (gamma)', '1/V', 'Table 12', min=-10.0,
          max=10.0),
    Param('bouc_wen_d', _BW.d, 'Piezo constant d of y = d*V - h', 'm/V', 'Table 12 (0.6025 um/V)',
          min=1e-12, max=1e-4),
    Param('bouc_wen_n', _BW.n, 'Bouc-Wen smoothness exponent n', '1', 'Section 3.4.3: n = 1',
          min=1.0, max=5.0),
    Param('mode_hz', _D.mode_hz, 'Assembled fundamental mode of APA + flapper', 'Hz',
          'Section 3.7: 1645 Hz by chirp', min=10.0, max=1e5),
    Param('damping_ratio', _D.damping_ratio, 'Damping ratio of the mode', '1',
          'Table 11: b/(2 sqrt(k m)) = 0.172', min=0.0, max=5.0),
    Param('coupling', _D.coupling, 'Static fraction of free stroke left under the flapper '
          'load, K_APA/(K_APA+K_flapper)', '1', 'Section 3.5.2: 1.264/(1.264+0.58)',
          min=1e-3, max=1.0),
    Param('lever', _D.lever, 'Nozzle-point displacement per APA-tip displacement, d_f/d_p', '1',
          'Table 13: 3.6/4.5', min=1e-3, max=10.0),
    Param('amplifier_mode', _D.amplifier_mode, 'Amplifier driving the stack (auto: '
          'chosen from the drive frequency, docs/beyond_thesis_plant.md)', '',
          'Section 3.6 (LA75C voltage) / Section 4.3 (charge)', choices=AMPLIFIER_MODES),
    Param('v_min', _D.v_min, 'Lowest amplifier output (piezo) voltage', 'V',
          'Section 3.6: -20 V', min=-20.0, max=150.0),
    Param('v_max', _D.v_max, 'Highest amplifier output (piezo) voltage', 'V',
          'Section 3.6: +150 V', min=-20.0, max=150.0),
    Param('slew_v_per_s', _D.slew_v_per_s, 'Amplifier slew limit, current limit / capacitance',
          'V/s', 'Section 3.6 2.4 A, Table 6 1.55 uF', min=1.0, max=1e9),
    Param('amp_bandwidth_hz', _D.amp_bandwidth_hz, 'Amplifier first-order bandwidth', 'Hz',
          'full-power bandwidth slew/(pi*170 V), docs/model.md', min=1.0, max=1e6),
    Param('charge_hysteresis_factor', _D.charge_hysteresis_factor,
          'Charge drive: share of the voltage-drive hysteresis left above the corner', '1',
          'fitted to Table 17 on the assembly, docs/model.md section 6', min=0.0, max=1.0),
    Param('charge_corner_hz', _D.charge_corner_hz,
          'Charge drive: DC-stabilisation corner below which the stack is voltage driven',
          'Hz', 'fitted to Table 17 on the assembly, docs/model.md section 6', min=1e-4,
          max=1e3),
    Param('internal_rate_hz', _D.internal_rate_hz, 'Internal integration rate of the plant',
          'Hz', 'docs/model.md', min=1e3, max=1e7, read_only=True),
    Param('strain_gauge_rate_hz', _D.strain_gauge_rate_hz,
          'Strain-gauge sample rate (0: every control step)', 'Hz', 'Section 3.6 (SG75)',
          min=0.0, max=1e6, read_only=True),
    Param('laser_rate_hz', _D.laser_rate_hz, 'Laser (ILD2300) sample rate (0: every control '
          'step)', 'Hz', 'Section 1.4: 1000 Hz', min=0.0, max=1e6, read_only=True),
    Param('strain_gauge_noise_m', _D.strain_gauge_noise_m, 'Strain-gauge noise, 1 sigma', 'm',
          'Section 3.7: ~0.1 um amplitude read as 3 sigma', min=0.0, max=1e-5),
    Param('laser_noise_m', _D.laser_noise_m, 'Laser noise, 1 sigma', 'm',
          'Section 3.7: ~0.1 um amplitude read as 3 sigma', min=0.0, max=1e-5),
    Param('strain_gauge_quantum_m', _D.strain_gauge_quantum_m, 'Strain-gauge quantisation step',
          'm', 'Table 6: 1 nm resolution', min=0.0, max=1e-6),
    Param('laser_quantum_m', _D.laser_quantum_m, 'Laser quantisation step', 'm',
          'Table 6: 1 nm resolution', min=0.0, max=1e-6),
    Param('seed', _D.seed, 'Seed of the sensor noise (runs are reproducible)', '', '',
          min=0, max=2**31 - 1, read_only=True),
    # Beyond the thesis (issue 10, docs/beyond_thesis_plant.md); the defaults change nothing.
    Param('rate_dependent', _D.rate_dependent, 'Bouc-Wen A follows the input rate (the '
          "hysteresis growth of Table 15), else Table 12's fixed set", '',
          'docs/beyond_thesis_plant.md'),
    Param('rate_law_hys_ref_percent', _RL.hys_ref_percent, 'Rate law: open-loop 0-150 V '
          'hysteresis at 1 Hz', '%', 'least squares on Table 15', min=0.1, max=50.0),
    Param('rate_law_slope_percent_per_decade', _RL.slope_percent_per_decade,
          'Rate law: hysteresis growth per decade of frequency', '%/decade',
          'least squares on Table 15', min=-20.0, max=20.0),
    Param('drive_select_crossover_hz', _DS.crossover_hz, "amplifier_mode 'auto': voltage "
          'drive below, charge drive above this dominant drive frequency', 'Hz',
          'Section 5.3: 10 Hz', min=0.01, max=1e4),
    Param('drive_select_boundary', _DS.boundary, "amplifier_mode 'auto': the side the "
          'crossover frequency itself belongs to', '', 'Table 16 ran 10 Hz on voltage drive',
          choices=('voltage', 'charge')),
    Param('drive_select_min_dwell_s', _DS.min_dwell_s, "amplifier_mode 'auto': least time "
          'between two hand-overs', 's', '5 cycles at 10 Hz (Tables 16/17)', min=0.0,
          max=100.0),
    Param('max_handover_step_v', _D.max_handover_step_v, 'Largest stack-voltage change a '
          'voltage/charge hand-over adds per control step', 'V',
          '0.1 um sensor noise (Section 3.7) / (d coupling lever)', min=1e-3, max=170.0),
    # The thesis's hardware against its model (issue 18, docs/model.md section 9).
    Param('flapper_mounted', _D.flapper_mounted, 'The flapper is mounted on the APA (false: '
          'the bare APA, coupling and lever 1, laser on the APA tip, none of the assembly '
          'terms below)', '', 'Section 3.4.5 and 4.2: Table 12 and Table 15 were measured '
          'on the bare APA, Fig. 60 and Tables 16-17 on the assembly'),
    Param('assembly_hysteresis_factor', _D.assembly_hysteresis_factor, "Mounted assembly's "
          "Bouc-Wen A over the bare APA's (bouc_wen_A)", '1', 'Fig. 60 (12.6 % open loop, '
          '5.26 % with the bare-APA compensator) and Table 16 at 10 Hz (7 % PI, 2 % PI + '
          'compensator), docs/model.md section 9', min=0.01, max=10.0),
    Param('assembly_shape_factor', _D.assembly_shape_factor, "Mounted assembly's Bouc-Wen B "
          "over the bare APA's (bouc_wen_B)", '1', 'Fig. 60 and Table 16 at 10 Hz, fitted '
          'with assembly_hysteresis_factor, docs/model.md section 9', min=0.01, max=10.0),
    Param('flapper_hysteresis_m', _D.flapper_hysteresis_m, 'Half-width of the play (lost '
          'motion) between the APA tip (strain gauge) and the nozzle point (laser), at the '
          'nozzle point', 'm', 'Table 16 at 0.05 Hz (1.0-1.3 %) and at 10 Hz (2 %, PI + '
          'compensator) closed on the gauge, docs/model.md section 9', min=0.0, max=5e-6),
]

RUN_SPECS = [
    Param('control_rate_hz', 0.0, 'Control step rate (one drive command per step; 0: the '
          'time mode\'s default, 10 kHz lockstep, 1 kHz real time)', 'Hz',
          'docs/model.md: Table 7 needs several kHz in simulation; Section 1.4: the laser '
          'samples at 1 kHz, the rate this host sustains in real time (docs/performance.md)',
          min=0.0, max=1e5, read_only=True),
    Param('time_mode', 'lockstep', 'lockstep: simulated time, plant owns /clock; realtime: '
          'wall-clock steps', '', '', choices=('lockstep', 'realtime'), read_only=True),
    Param('running', True, 'Step the plant (false: hold, for a runner that starts it '
          'once the graph is up or paces it to its recorder)', '', ''),
    Param('min_subscribers', 1, 'Start only when this many subscribers see `measurement`',
          '', '', min=0, max=100),
    Param('duration_s', 0.0, 'Stop stepping after this much plant time (0: never)', 's', '',
          min=0.0, max=1e6),
    Param('lockstep_timeout_s', 1.0, 'Wall time without the drive for the current step '
          'before the measurement is published again', 's', '', min=0.01, max=60.0),
    Param('lockstep_watchdog_s', 5.0, 'Lockstep: wall time without a drive before a '
          'command-timeout fault and stepping at safe_voltage (0: off)', 's',
          'Section 3.6 emergency stop; docs/faults.md, "Parameters in detail"', min=0.0,
          max=600.0),
    Param('command_timeout_s', 0.05, 'Real time: no fresh drive received for this long '
          'drives the stack to safe_voltage and raises a fault', 's',
          'Section 3.6 emergency stop', min=1e-4, max=10.0),
    Param('safe_voltage', 0.0, 'Voltage applied on a command timeout', 'V', '', min=-20.0,
          max=150.0),
    Param('clock_period_s', 1e-3, 'Lockstep: publish /clock every this much plant time (the '
          'other nodes pair by stamp, so their clocks only need to follow, not lead)', 's',
          'docs/performance.md', min=0.0, max=1.0, read_only=True),
    Param('publish_applied', False, 'Publish `applied_drive`: the voltage in force over each '
          'control interval and the age of the sample it answered', '', 'docs/performance.md',
          read_only=True),
    Param('diagnostics_period_s', 0.1, 'Period of the diagnostics message (plant time)', 's',
          '', min=1e-3, max=100.0),
]


def control_rate(values):
    """Return the control rate (Hz) a plant with these parameters steps at (0: the default)."""
    r = float(values['control_rate_hz'])
    if r > 0.0:
        return r
    return LOCKSTEP_RATE_HZ if values['time_mode'] == 'lockstep' else REALTIME_RATE_HZ


_BW_FIELDS = {f.name for f in fields(BoucWenParams)}
# PlantParams fields a parameter sets directly (bouc_wen_* set the nested BoucWenParams).
PLANT_FIELDS = {f.name for f in fields(PlantParams)} - {'bouc_wen'}


def plant_params_from(values):
    """Build PlantParams from a parameter dict (unknown names ignored)."""
    bw = BoucWenParams(**{k[len('bouc_wen_'):]: v for k, v in values.items()
                          if k.startswith('bouc_wen_') and k[len('bouc_wen_'):] in _BW_FIELDS})
    kw = {k: v for k, v in values.items() if k in PLANT_FIELDS and k not in _NESTED}
    kw['seed'] = int(kw.get('seed', 0))
    for prefix, cls in _NESTED.items():
        names = {f.name for f in fields(cls)}
        sub = {k[len(prefix) + 1:]: v for k, v in values.items() if k.startswith(prefix + '_')
               and k[len(prefix) + 1:] in names}
        kw[prefix] = cls(**sub)
    return replace(PlantParams(**kw), bouc_wen=bw)


def changes_plant(changed):
    """Return whether a set of changed parameter names touches the plant model."""
    return any(name in PLANT_FIELDS or name.startswith('bouc_wen_') for name in changed)
