"""Scenario files: one experiment of the thesis campaign, checked before anything starts.

A scenario is a YAML mapping (config/scenarios/*.yaml):

    name: table16_10hz_pi_comp          # folder name of the run
    reproduces: Table 16 test 6 / Fig. 65
    thesis: {hysteresis_percent: 2.0}   # what the thesis measured there
    description: ...                    # in its own words
    differences: ...                    # why the simulator's figure differs from the
                                        # thesis's (campaign.md's side-by-side table)
    control_rate_hz: 10000.0
    seed: 0
    quick: true                         # part of the quick campaign subset
    nodes:                              # ROS parameters per node (names as declared)
      reference_generator: {kind: sine, amplitude: 7.5e-6, ...}
      pi_controller: {mode: pi_feedforward}
      plant_simulator: {...}
      bouc_wen_compensator: {...}
      hysteresis_analyzer: {...}
    bouc_wen_set: table12               # optional: a named set for the compensator
    profiles: [thesis, tuned]           # controller profiles to run (default [thesis])
    identifies: false                   # a campaign identification run (issue 18)
    identified_model: bare_apa          # identification runs: the model it identifies
    tuned_model: assembly               # the identified model the tuned profile uses
    analysis: {kind: cycles|step|chirp, gauge: false, model_error: false}
                                        # gauge: also read the strain gauge; model_error:
                                        # Section 4.2's model-vs-measurement figure
    checks:                             # pass/fail against the thesis and the specs
      - {metric: hysteresis_percent, max: 2.0, source: Table 16}   # profile: X limits it

Profiles (issue 18, docs/campaign.md): `thesis` runs the thesis's PI (THESIS_GAINS, Section
4.3, the unit reading in docs/campaign.md) and reads hysteresis the thesis's way (the check
metric hysteresis_percent is evaluated on hysteresis_thesis_percent) with the compensator
identified on the bare APA (Section 3.4.5); `tuned` runs the project's tuning on the model
`tuned_model` names: its compensator is identify's fit to that identification run, its
gains TUNED_GAINS[tuned_model] at the scenario's rate (`tune` on that identified model),
where the scenario's pi_controller sets no gains of its own.

Unknown keys, wrong types and missing fields raise ScenarioError with one line that
names the file, the key and what was expected.
"""

from dataclasses import dataclass, field, replace
import os


from ..core.bouc_wen import NAMED_SETS
from ..executables import GRAPH_NODES
from ..schema.params import check_value

NODE_NAMES = tuple(GRAPH_NODES)
ANALYSIS_KINDS = ('cycles', 'step', 'chirp')
CHECK_KEYS = {'metric', 'max', 'min', 'source', 'profile'}
PROFILES = ('thesis', 'tuned')
# Section 4.3: the LabVIEW PI "K_p 0.05 and K_i 250" (printed as um/V), read as amplifier-
# input volts per um (per um s for K_i): the NI output drives the LA75C, gain 20, so at
# the piezo kp = 0.05 x 20 V/um = 1e6 V/m and ki = 250 x 20 V/(um s) = 5e9 V/(m s)
# (docs/campaign.md has the readings considered).
THESIS_GAINS = {'kp': 0.05 * 20.0 * 1e6, 'ki': 250.0 * 20.0 * 1e6}
# Those gains ring below a few kHz in discrete time (ki x stroke gain x d / rate = 0.33 at
# 5 kHz, 1.65 at 1 kHz): thesis-profile runs step at least this fast (docs/campaign.md).
THESIS_MIN_RATE_HZ = 5000.0
# The identified models (issue 18), each fitted by the campaign with `identify` to its own
# open-loop 1 Hz triangle run (identified_model): the bare APA as the thesis fitted Table 12
# (Section 3.4.5; stroke gain 1, the laser on the APA tip), and the mounted assembly the
# loop actually drives (the laser at the nozzle point, the design stroke gain of Section
# 3.5.2 and Table 13). The thesis profile always uses the bare APA's.
IDENTIFIED_MODELS = ('bare_apa', 'assembly')
# The project's own tuning: `tune` (core/tuning.py, Table 7's step spec, mode pi) on each
# identified model (its stack on the design assembly, coupling 0.685, lever 0.8), one set
# per control rate the tuned runs use (docs/campaign.md section 0). test_tuning.py re-runs
# both at 10 kHz. On the assembly's wider loop (smaller slope d - A) the same margins allow
# a larger integral gain; the bare APA's gains suit a plant with the bare APA's stack (the
# rate-dependent beyond_* plant).
TUNED_GAINS = {
    'assembly': {
        1000.0: {'kp': 3785630.8512543715, 'ki': 4285333787.648737,
                 'tracking_time_constant': 0.016},
        2000.0: {'kp': 1089222.578678249, 'ki': 4593783539.435314,
                 'tracking_time_constant': 0.00025},
        5000.0: {'kp': 927114.0898235918, 'ki': 7890747345.89327,
                 'tracking_time_constant': 0.0001},
        10000.0: {'kp': 61386.35337028571, 'ki': 6643402886.159652,
                  'tracking_time_constant': 0.0002}},
    'bare_apa': {
        1000.0: {'kp': 2813552.411198329, 'ki': 3153266005.487162,
                 'tracking_time_constant': 0.00025},
        2000.0: {'kp': 1906762.5603399915, 'ki': 4724639440.297931,
                 'tracking_time_constant': 0.0004035784284567021},
        5000.0: {'kp': 798163.354495991, 'ki': 6573311587.461331,
                 'tracking_time_constant': 0.00012142484710727801},
        10000.0: {'kp': 5149.260453998797, 'ki': 5110966247.12116,
                  'tracking_time_constant': 0.0001}}}


class ScenarioError(ValueError):
    """A scenario file that cannot be run, with the one-line reason."""


@dataclass
class Scenario:
    """A validated scenario (see the module docstring for the file layout)."""

    path: str
    name: str
    reproduces: str
    description: str
    control_rate_hz: float
    nodes: dict
    analysis: dict
    checks: list
    thesis: dict = field(default_factory=dict)
    seed: int = 0
    quick: bool = False
    bouc_wen_set: str = ''
    time_mode: str = 'lockstep'
    profiles: list = field(default_factory=lambda: ['thesis'])
    identifies: bool = False
    identified_model: str = 'bare_apa'
    tuned_model: str = 'assembly'
    differences: str = ''

    def as_dict(self):
        return {k: getattr(self, k) for k in (
            'name', 'reproduces', 'description', 'control_rate_hz', 'nodes', 'analysis',
            'checks', 'thesis', 'seed', 'quick', 'bouc_wen_set', 'time_mode', 'profiles',
            'identifies', 'identified_model', 'tuned_model', 'differences')}


_FIELDS = {
    'name': (str, True), 'reproduces': (str, True), 'description': (str, True),
    'control_rate_hz': (float, True), 'nodes': (dict, True), 'analysis': (dict, True),
    'checks': (list, False), 'thesis': (dict, False), 'seed': (int, False),
    'quick': (bool, False), 'bouc_wen_set': (str, False), 'time_mode': (str, False),
    'profiles': (list, False), 'identifies': (bool, False),
    'identified_model': (str, False), 'tuned_model': (str, False),
    'differences': (str, False),
}


def _type_ok(value, kind):
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, kind)


def _node_specs():
    from ..executables import node_specs
    return {name: node_specs(name) for name in GRAPH_NODES}


def _check_node_params(where, node, values, specs):
    by_name = {s.name: s for s in specs}
    for key, value in values.items():
        if key == 'use_sim_time':
            continue
        spec = by_name.get(key)
        if spec is None:
            raise ScenarioError(f'{where}: nodes.{node}: unknown parameter {key!r} '
                                f'(expected one of {", ".join(sorted(by_name))})')
        problem = check_value(spec, value, int_for_double=True)
        if problem:
            raise ScenarioError(f'{where}: nodes.{node}.{key}: {problem}')


def load(path):
    """Read and validate a scenario file; raise ScenarioError with a one-line reason."""
    from ..inputs import check_name, InputError, load_yaml
    where = os.path.basename(path)
    try:
        data = load_yaml(path, 'scenario')
    except InputError as e:
        raise ScenarioError(str(e)) from None
    if not isinstance(data, dict):
        raise ScenarioError(f'{where}: expected a mapping of scenario keys')
    for key in data:
        if key not in _FIELDS:
            raise ScenarioError(f'{where}: unknown key {key!r} (expected one of '
                                f'{", ".join(sorted(_FIELDS))})')
    for key, (kind, required) in _FIELDS.items():
        if key not in data:
            if required:
                raise ScenarioError(f'{where}: missing key {key!r} ({kind.__name__})')
            continue
        if not _type_ok(data[key], kind):
            raise ScenarioError(f'{where}: {key}: expected {kind.__name__}, '
                                f'got {data[key]!r}')
    try:
        # The run's folder is <out>/<name>: no separator, no '..', nothing hidden.
        check_name(data['name'], 'name')
    except InputError as e:
        raise ScenarioError(f'{where}: {e}') from None
    specs = _node_specs()
    for node, values in data['nodes'].items():
        if node not in NODE_NAMES:
            raise ScenarioError(f'{where}: nodes: unknown node {node!r} (expected one of '
                                f'{", ".join(NODE_NAMES)})')
        if not isinstance(values, dict):
            raise ScenarioError(f'{where}: nodes.{node}: expected a mapping of parameters')
        _check_node_params(where, node, values, specs[node])
    kind = data['analysis'].get('kind')
    if kind not in ANALYSIS_KINDS:
        raise ScenarioError(f'{where}: analysis.kind: expected one of '
                            f'{", ".join(ANALYSIS_KINDS)}, got {kind!r}')
    for flag in ('gauge', 'model_error'):
        if not isinstance(data['analysis'].get(flag, False), bool):
            raise ScenarioError(f'{where}: analysis.{flag}: expected true or false, got '
                                f'{data["analysis"][flag]!r}')
        if data['analysis'].get(flag) and kind != 'cycles':
            raise ScenarioError(f'{where}: analysis.{flag}: needs analysis.kind cycles')
    for i, check in enumerate(data.get('checks', [])):
        if not isinstance(check, dict) or 'metric' not in check or \
                not set(check) <= CHECK_KEYS or not ({'max', 'min'} & set(check)):
            raise ScenarioError(f'{where}: checks[{i}]: expected {{metric, max|min, source}}, '
                                f'got {check!r}')
    profiles = data.get('profiles', ['thesis'])
    if not profiles or any(p not in PROFILES for p in profiles) or \
            len(set(profiles)) != len(profiles):
        raise ScenarioError(f'{where}: profiles: expected distinct names out of '
                            f'{", ".join(PROFILES)}, got {profiles!r}')
    for key in ('identified_model', 'tuned_model'):
        if data.get(key, IDENTIFIED_MODELS[0]) not in IDENTIFIED_MODELS:
            raise ScenarioError(f'{where}: {key}: expected one of '
                                f'{", ".join(IDENTIFIED_MODELS)}, got {data[key]!r}')
    gains = TUNED_GAINS[data.get('tuned_model', 'assembly')]
    if 'tuned' in profiles and float(data['control_rate_hz']) not in gains:
        raise ScenarioError(f'{where}: profile tuned: no tuned gains for '
                            f'{data["control_rate_hz"]} Hz (scenario.TUNED_GAINS has '
                            f'{", ".join(f"{r:g}" for r in gains)} Hz)')
    for i, check in enumerate(data.get('checks', [])):
        if 'profile' in check and check['profile'] not in profiles:
            raise ScenarioError(f'{where}: checks[{i}].profile: expected one of '
                                f'{", ".join(profiles)}, got {check["profile"]!r}')
    bw_set = data.get('bouc_wen_set', '')
    if bw_set and bw_set not in NAMED_SETS:
        raise ScenarioError(f'{where}: bouc_wen_set: expected one of '
                            f'{", ".join(sorted(NAMED_SETS))}, got {bw_set!r}')
    if data.get('time_mode', 'lockstep') not in ('lockstep', 'realtime'):
        raise ScenarioError(f'{where}: time_mode: expected lockstep or realtime')
    if data['control_rate_hz'] <= 0:
        raise ScenarioError(f'{where}: control_rate_hz: expected > 0')
    return Scenario(path=path, **{k: data[k] for k in data})


def for_profile(scenario, profile):
    """Return the scenario as run under this profile.

    `thesis` closed-loop runs step at least THESIS_MIN_RATE_HZ (open-loop and
    feedforward runs have no PI to ring).
    """
    mode = scenario.nodes.get('pi_controller', {}).get('mode', 'pi_feedforward')
    if profile == 'thesis' and mode in ('pi', 'pi_feedforward') and \
            scenario.control_rate_hz < THESIS_MIN_RATE_HZ:
        return replace(scenario, control_rate_hz=THESIS_MIN_RATE_HZ)
    return scenario


def model_for(scenario, profile):
    """Return the identified model whose compensator a run of this profile holds."""
    return scenario.tuned_model if profile == 'tuned' else 'bare_apa'


def node_parameters(scenario, profile=None, compensator=None):
    """Return the per-node parameter dicts this scenario sets (before graph defaults).

    ``profile`` 'thesis' replaces the PI gains by THESIS_GAINS, 'tuned' fills in
    TUNED_GAINS of the scenario's tuned_model; ``compensator`` (a dict of bouc_wen_*
    values, e.g. from the campaign's identification run of the profile's model, see
    model_for) is the compensator's model where the scenario does not set one itself.
    """
    nodes = {n: dict(v) for n, v in scenario.nodes.items()}
    if profile == 'thesis':
        nodes.setdefault('pi_controller', {}).update(THESIS_GAINS)
    elif profile == 'tuned':
        rate = float(scenario.control_rate_hz)
        for k, v in TUNED_GAINS[scenario.tuned_model][rate].items():
            nodes.setdefault('pi_controller', {}).setdefault(k, v)
    if scenario.bouc_wen_set:
        # The compensator's model only: the plant is the one default plant (issue 18), and
        # a compensator holding the plant's own set would invert it exactly.
        p = NAMED_SETS[scenario.bouc_wen_set]
        for k in ('A', 'B', 'C', 'd', 'n'):
            nodes.setdefault('bouc_wen_compensator', {}).setdefault(f'bouc_wen_{k}',
                                                                    float(getattr(p, k)))
    for k, v in (compensator or {}).items():
        nodes.setdefault('bouc_wen_compensator', {}).setdefault(k, float(v))
    nodes.setdefault('plant_simulator', {})['seed'] = int(scenario.seed)
    return nodes
