"""load_params applies identify's output to running nodes in one atomic set per node.

Issue 21: `ros2 param load` applies a file one value at a time, so a set valid only as a
whole ended half applied (old A, new d). Scaling Table 12's A and d together keeps the
compensator's invertibility margin d / (2AB/(B+C)) = 1.615; A doubled alone needs
d > 7.46e-7 m/V and is refused with the old d = 6.02e-7 m/V.
"""

import pytest
import yaml

from piezo_flapper_ros.cli import load_params
from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.runner.graph import Client, Graph, graph_parameters
from piezo_flapper_ros.schema.params_file import node_key

BW = thesis.BW_TABLE12
NODE = '/bouc_wen_compensator'


def _file(path, A, d, key=NODE):
    # identify's layout: a node-keyed section, A before d.
    path.write_text(yaml.safe_dump({key: {'ros__parameters': {
        'bouc_wen_A': A, 'bouc_wen_B': BW['B'], 'bouc_wen_C': BW['C'], 'bouc_wen_d': d}}},
        sort_keys=False))
    return str(path)


@pytest.fixture
def graph():
    # Per test: conftest gives each test its own ROS domain, load_params joins that one.
    g = Graph(graph_parameters({}, 10000.0), processes=False,
              nodes=('bouc_wen_compensator',)).start()
    client = Client('load_params_probe')
    try:
        assert client.spin_until(lambda: client.node.count_publishers('/feedforward') > 0,
                                 60.0)
        yield g, client
    finally:
        client.close()
        g.stop()


def _values(client):
    return client.get_parameters(NODE, ['bouc_wen_A', 'bouc_wen_d'], timeout=30.0)


def _reset(client):
    ok, why = client.set_parameters_atomically(
        NODE, {'bouc_wen_A': BW['A'], 'bouc_wen_d': BW['d']}, timeout=30.0)
    assert ok, why


def test_one_value_at_a_time_ends_half_applied(graph):
    # What `ros2 param load` does with the same file: A refused, d taken.
    _, client = graph
    _reset(client)
    res = client.set_parameters(NODE, {'bouc_wen_A': 2 * BW['A']}, timeout=30.0)
    assert res[0][0] is False and 'invertibility' in res[0][1]
    assert client.set_parameters(NODE, {'bouc_wen_d': 2 * BW['d']}, timeout=30.0)[0][0]
    assert _values(client) == {'bouc_wen_A': BW['A'], 'bouc_wen_d': 2 * BW['d']}


def test_load_params_applies_the_whole_set(graph, tmp_path, capsys):
    _, client = graph
    _reset(client)
    path = _file(tmp_path / 'params.yaml', 2 * BW['A'], 2 * BW['d'])
    assert load_params.main([path, '--timeout', '30']) == load_params.EXIT_OK
    assert _values(client) == {'bouc_wen_A': 2 * BW['A'], 'bouc_wen_d': 2 * BW['d']}
    assert capsys.readouterr().out.strip() == (
        f'load_params: {NODE}: 4 parameters set in one atomic set')


def test_a_refused_set_changes_nothing(graph, tmp_path, capsys):
    _, client = graph
    _reset(client)
    # A quadrupled with d doubled: 2AB/(B+C) = 4 x 3.73e-7 = 1.49e-6 m/V > d = 1.20e-6.
    path = _file(tmp_path / 'bad.yaml', 4 * BW['A'], 2 * BW['d'])
    assert load_params.main([path, '--timeout', '30']) == load_params.EXIT_REFUSED
    err = capsys.readouterr().err.strip()
    assert err.startswith(f'load_params: {NODE}: refused, nothing of its set applied:')
    assert 'invertibility' in err and len(err.splitlines()) == 1
    assert _values(client) == {'bouc_wen_A': BW['A'], 'bouc_wen_d': BW['d']}


def test_wildcard_sections_need_the_node(graph, tmp_path, capsys):
    _, client = graph
    _reset(client)
    path = _file(tmp_path / 'any.yaml', 2 * BW['A'], 2 * BW['d'], key='/**')
    assert load_params.main([path]) == load_params.EXIT_BAD_INPUT
    assert '--node' in capsys.readouterr().err
    assert load_params.main([path, '--node', NODE, '--timeout', '30']) == load_params.EXIT_OK
    assert _values(client)['bouc_wen_d'] == 2 * BW['d']


def test_identify_keys_name_the_node(tmp_path):
    # identify writes node_key() sections: load_params takes them without --node.
    path = _file(tmp_path / 'p.yaml', BW['A'], BW['d'], key=node_key('bouc_wen_compensator',
                                                                     'act2'))
    assert [fq for fq, _ in load_params.node_sets(path)] == ['/act2/bouc_wen_compensator']


def test_bad_files_are_one_line_exit_2(tmp_path, capsys):
    assert load_params.main([str(tmp_path / 'missing.yaml')]) == load_params.EXIT_BAD_INPUT
    (tmp_path / 'empty.yaml').write_text('')
    assert load_params.main([str(tmp_path / 'empty.yaml')]) == load_params.EXIT_BAD_INPUT
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2 and all(x.startswith('load_params: parameter file') for x in lines)
