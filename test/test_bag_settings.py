"""Which analysis a bag gets and with what settings: run_info, snapshot, events, defaults.

Synthetic bags from test/bag_runs.py; no ROS graph runs here.
"""

import numpy as np
import pytest

from piezo_flapper_ros.bag import analysis
from piezo_flapper_ros.bag.recorder import write_bag
from piezo_flapper_ros.bag.settings import AnalysisError, DEFAULT_OUTPUT, resolve_settings

from bag_runs import analyze_bag, CYCLES, F, sine_run, START, TOPICS, ts


def test_defaults_are_the_online_analyzer_nodes():
    # One schema for both (schema/hysteresis_analyzer.py, schema/topics.py): no copies.
    from piezo_flapper_ros.bag import settings
    from piezo_flapper_ros.schema import hysteresis_analyzer as node, topics
    defaults = {p.name: p.default for p in node.SPECS}
    assert settings.DEFAULT_INPUT == defaults['input_signal'] == 'reference'
    assert settings.DEFAULT_OUTPUT == defaults['output_signal'] == 'laser'
    assert settings.DEFAULT_SAMPLE_RATE_HZ == defaults['sample_rate_hz']
    assert analysis.ONLINE_FIGURES == topics.ANALYSIS_FIGURES
    assert analysis.ESTIMATE_NAMES == ('A', 'B', 'C', 'd')


def test_settings_fall_back_from_run_info_to_snapshot_to_events():
    snapshot = {'parameters': {
        '/reference_generator': {'kind': 'triangle', 'frequency_hz': 4.0, 't_step': 0.1},
        '/hysteresis_analyzer': {'period_s': 0.5, 'input_signal': 'drive',
                                 'sample_rate_hz': 0.0}}}
    s = resolve_settings(snapshot)
    assert (s.kind, s.period_s, s.input_signal, s.output_signal, s.sample_rate_hz) == \
        ('triangle', 0.5, 'drive', DEFAULT_OUTPUT, 0.0)
    assert s.sources['period_s'] == 'run_info.parameters /hysteresis_analyzer'
    # run_info's analysis settings win over the snapshot, overrides over both.
    s = resolve_settings(dict(snapshot, analysis={'period_s': 0.25}), overrides={'kind': 'sine'})
    assert (s.kind, s.period_s) == ('sine', 0.25)
    # Without an analyzer, the period comes from the reference: 1 / 4 Hz.
    s = resolve_settings({}, events={'/reference_generator': {'kind': 'sine',
                                                              'frequency_hz': 4.0}})
    assert s.period_s == 0.25 and s.sources['kind'] == 'parameter_events /reference_generator'
    # A ramp's period is both legs (Fig. 59).
    assert resolve_settings({}, events={'/reference_generator': {
        'kind': 'ramp', 'leg_s': 10.0}}).period_s == 20.0
    with pytest.raises(AnalysisError, match='--kind'):
        resolve_settings({})
    with pytest.raises(AnalysisError, match='period'):
        resolve_settings({}, overrides={'kind': 'sine'})


PE = 'rcl_interfaces/msg/ParameterEvent'


def value(cls, kind, **field):
    """An rcl_interfaces/ParameterValue of ParameterType ``kind`` (4 string, 3 double)."""
    empty = np.array([], dtype=float)
    kw = dict(type=kind, bool_value=False, integer_value=0, double_value=0.0, string_value='',
              byte_array_value=np.array([], dtype=np.uint8),
              bool_array_value=np.array([], dtype=bool),
              integer_array_value=np.array([], dtype=np.int64), double_array_value=empty,
              string_array_value=[])
    kw.update(field)
    return cls(**kw)


def test_kind_from_parameter_events_when_the_bag_has_no_run_info(tmp_path):
    store = ts()
    pe = store.types[PE]
    par = store.types['rcl_interfaces/msg/Parameter']
    val = store.types['rcl_interfaces/msg/ParameterValue']
    stamp = store.types['builtin_interfaces/msg/Time'](sec=0, nanosec=0)
    decl = pe(stamp=stamp, node='/reference_generator', new_parameters=[
        par(name='kind', value=value(val, 4, string_value='sine')),
        par(name='frequency_hz', value=value(val, 3, double_value=F))],
        changed_parameters=[], deleted_parameters=[])
    change = pe(stamp=stamp, node='/reference_generator', new_parameters=[],
                changed_parameters=[par(name='frequency_hz',
                                    value=value(val, 3, double_value=20.0))],
                deleted_parameters=[])
    msgs, *_ = sine_run()
    ev = [('/parameter_events', START - 2, bytes(store.serialize_cdr(decl, PE))),
          ('/parameter_events', START - 1, bytes(store.serialize_cdr(change, PE)))]
    write_bag(tmp_path / 'b', dict(TOPICS, **{'/parameter_events': PE}),
              ev + msgs)
    rep = analyze_bag(tmp_path / 'b')
    assert rep['settings']['kind'] == 'sine'
    assert rep['settings']['period_s'] == pytest.approx(1.0 / F)   # the declared 10 Hz
    assert rep['parameter_changes'] == [{'log_time_ns': START - 1, 'node': '/reference_generator',
                                         'name': 'frequency_hz', 'value': 20.0}]
    assert len(rep['hysteresis_percent']['per_cycle']) == CYCLES
