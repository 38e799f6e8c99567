"""--params-file checking (schema/params_file.py): a node refuses a bad file before it spins.

Each bad file is given to a real node process; the process must exit with status 2
and one line on stderr naming the file, the section and key, and what was expected.
The section matching and the typing of scalars are checked against what rclpy 9.1.2
itself applies to a node, so the checker refuses exactly what rclpy would drop.
"""

import os
import subprocess
import sys

import pytest
import rclpy
from rclpy.context import Context

from piezo_flapper_ros.core import thesis
from piezo_flapper_ros.runner.graph import Client
from piezo_flapper_ros.schema import params_file as pf
from piezo_flapper_ros.schema.params import Param

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PI = '/pi_controller'


def _spawn(node, path, *extra):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
    return subprocess.Popen(
        [sys.executable, '-m', f'piezo_flapper_ros.nodes.{node}', '--ros-args',
         '--params-file', str(path), *extra],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


# (file text, node, what the one line must say). Every case is a value rclpy would drop
# or refuse with no word of the file; the expected texts come from the node's specs
# (pi_controller.py: u_max in [-20, 150] V, Section 3.6; modes of Fig. 41).
BAD = {
    'unknown_key_own_section': (
        '/pi_controller:\n  ros__parameters:\n    kpp: 1.0e6\n', 'pi_controller',
        ["line 3", "[/pi_controller] kpp", "not a parameter of /pi_controller",
         "did you mean 'kp'"]),
    'unknown_key_bare_name': (
        'pi_controller:\n  ros__parameters:\n    mode: pi\n    antiwind: none\n',
        'pi_controller', ["line 4", "[/pi_controller] antiwind", "did you mean 'antiwindup'"]),
    'unknown_key_wildcard': (
        '/**:\n  ros__parameters:\n    use_sim_tme: true\n', 'bouc_wen_compensator',
        ["[/**] use_sim_tme", "not a parameter of /bouc_wen_compensator",
         "did you mean 'use_sim_time'"]),
    'unknown_key_nested_namespace_wildcard': (
        '/**/plant_simulator:\n  ros__parameters:\n    dampig_ratio: 0.2\n',
        'plant_simulator', ["[/**/plant_simulator] dampig_ratio",
                            "did you mean 'damping_ratio'"]),
    'int_for_double': (
        '/pi_controller:\n  ros__parameters:\n    kp: 1\n', 'pi_controller',
        ["[/pi_controller] kp", "expected a double (write 1.0, not 1), got integer 1"]),
    'string_for_bool': (
        '/plant_simulator:\n  ros__parameters:\n    running: "yes"\n', 'plant_simulator',
        ["[/plant_simulator] running", "expected a bool, got string 'yes'"]),
    'out_of_range': (
        '/*:\n  ros__parameters:\n    u_max: 200.0\n', 'pi_controller',
        ["[/*] u_max", "expected a double in [-20, 150], got 200.0"]),
    'int_out_of_range': (
        '/plant_simulator:\n  ros__parameters:\n    seed: -1\n', 'plant_simulator',
        ["[/plant_simulator] seed", "expected an integer in [0, 2147483647], got -1"]),
    'not_a_choice': (
        '/pi_controller:\n  ros__parameters:\n    mode: fast\n', 'pi_controller',
        ["[/pi_controller] mode",
         "expected one of open_loop, feedforward, pi, pi_feedforward, got 'fast'"]),
    'not_finite': (
        '/pi_controller:\n  ros__parameters:\n    kp: .nan\n', 'pi_controller',
        ["[/pi_controller] kp", "expected a finite double, got nan"]),
    'yaml_does_not_parse': (
        '/pi_controller:\n  ros__parameters:\n    kp: [1.0\n', 'pi_controller',
        ["YAML does not parse"]),
    'value_before_ros_parameters': (
        '/pi_controller:\n  kp: 1.0\n', 'pi_controller',
        ["line 2", "expected a node name or namespace mapping"]),
    'key_without_value': (
        '/pi_controller:\n  ros__parameters:\n    kp:\n', 'pi_controller',
        ["[/pi_controller] kp: expected a value, got none"]),
    'mixed_list': (
        '/pi_controller:\n  ros__parameters:\n    kp: [1.0, x]\n', 'pi_controller',
        ["[/pi_controller] kp: expected a list of one type"]),
    'bad_character_in_name': (
        '/pi-controller:\n  ros__parameters:\n    kp: 1.0\n', 'pi_controller',
        ["section '/pi-controller': expected a node name or namespace of letters"]),
    'wildcard_inside_segment': (
        '/pi_*:\n  ros__parameters:\n    kp: 1.0\n', 'pi_controller',
        ["section '/pi_*': a wildcard must be a whole name segment"]),
}


def _specs(node):
    if node == 'plant_simulator':
        from piezo_flapper_ros.schema.plant_simulator import MODEL_SPECS, RUN_SPECS
        return MODEL_SPECS + RUN_SPECS
    module = __import__(f'piezo_flapper_ros.nodes.{node}', fromlist=['SPECS'])
    return module.SPECS


class _Declared:
    # What Check.finish reads of a node: its name and its declared parameters (rclpy's
    # public Node.list_parameters, which answers with a ListParametersResult).
    def __init__(self, node, specs):
        self._fq = f'/{node}'
        self._names = [s.name for s in specs]

    def get_fully_qualified_name(self):
        return self._fq

    def list_parameters(self, prefixes, depth):
        from rcl_interfaces.msg import ListParametersResult
        return ListParametersResult(names=list(self._names))


def _check_in_process(path, node):
    # The checks run_node makes, in the order it makes them, without a process.
    specs = _specs(node)
    try:
        check = pf.Check(['x', '--ros-args', '--params-file', str(path)])
        check.check_specs(f'/{node}', specs)
        check.finish(_Declared(node, specs))
    except pf.ParamsFileError as e:
        return str(e)
    return ''


def test_every_bad_file_is_refused_in_one_line(tmp_path):
    refused = {}
    for case, (text, node, want) in BAD.items():
        path = tmp_path / f'{case}.yaml'
        path.write_text(text)
        line = _check_in_process(path, node)
        refused[case] = (str(path) in line and '\n' not in line
                         and all(w in line for w in want), line)
    assert len(refused) == 16
    assert all(ok for ok, _ in refused.values()), refused


# One case of each kind through a real node process (each costs a process start).
IN_PROCESS_ONLY = set(BAD) - {'unknown_key_own_section', 'unknown_key_nested_namespace_wildcard',
                              'int_for_double', 'out_of_range', 'yaml_does_not_parse'}


def test_bad_files_end_the_node_with_status_2_and_one_line(tmp_path):
    procs = {}
    for case, (text, node, _) in BAD.items():
        if case in IN_PROCESS_ONLY:
            continue
        path = tmp_path / f'{case}.yaml'
        path.write_text(text)
        procs[case] = (_spawn(node, path), path)
    missing = tmp_path / 'nowhere' / 'params.yaml'
    procs['missing_file'] = (_spawn('hysteresis_analyzer', missing), missing)
    failures = []
    for case, (p, path) in procs.items():
        out, err = p.communicate(timeout=60.0)
        lines = err.splitlines()
        want = ['no such file'] if case == 'missing_file' else BAD[case][2]
        if (p.returncode != 2 or len(lines) != 1 or str(path) not in lines[0]
                or not all(w in lines[0] for w in want)):
            failures.append((case, p.returncode, err))
    # 5 bad files on three nodes + 1 missing file: each refused with exactly one line.
    assert len(procs) == 6
    assert not failures, failures


def test_shared_file_is_accepted_and_its_values_are_in_force(tmp_path):
    # One file for the whole graph: sections for other nodes (and other namespaces) are
    # left alone; '/**' holds a key every node declares.
    path = tmp_path / 'graph.yaml'
    path.write_text(
        '/**:\n  ros__parameters:\n    use_sim_time: false\n'
        '/plant_simulator:\n  ros__parameters:\n    damping_ratio: 0.2\n    bogus: 1\n'
        'act2:\n  pi_controller:\n    ros__parameters:\n      kpp: 3.0\n'
        '/pi_controller:\n  ros__parameters:\n    kp: 2.5e5\n    mode: pi\n'
        '    u_max: 150\n')
    # u_max: 150 is an integer for a double: refused...
    p = _spawn('pi_controller', path)
    _, err = p.communicate(timeout=60.0)
    assert p.returncode == 2 and 'u_max' in err and 'bogus' not in err
    # ...written 150.0, the file is good for pi_controller, whatever plant_simulator's
    # section holds.
    path.write_text(path.read_text().replace('u_max: 150\n', 'u_max: 150.0\n'))
    p = _spawn('pi_controller', path)
    client = Client()
    try:
        got = client.get_parameters(PI, ['kp', 'mode', 'u_max', 'use_sim_time'],
                                    timeout=60.0)
        assert p.poll() is None
    finally:
        client.close()
        p.terminate()
        _, err = p.communicate(timeout=30.0)
    assert got == {'kp': 2.5e5, 'mode': 'pi', 'u_max': thesis.AMP_OUTPUT_MAX_V,
                   'use_sim_time': False}
    assert 'parameter file' not in err


# Section forms (as written in a file) and the nodes rclpy applies them to, measured here
# by creating a node and reading what rclpy took from the file.
SECTIONS = ['/pi', 'pi', '/**', '/**/pi', '/*', '/*/pi', 'ns:\n  pi', '/ns:\n  pi',
            '/ns/pi', '/ns/*', '/**/ns/**', '/*/*', '**', '*', '/ns/**', 'pi/**']
NAMES = [('pi', ''), ('pi', '/ns'), ('pi', '/a/ns'), ('other', '/ns')]


def _rclpy_overrides(path, name, ns, domain):
    ctx = Context()
    rclpy.init(context=ctx, args=['x', '--ros-args', '--params-file', str(path)],
               domain_id=domain)
    try:
        node = rclpy.create_node(name, namespace=ns or None, context=ctx,
                                 start_parameter_services=False, enable_rosout=False)
        try:
            return {k: p.value for k, p in node._parameter_overrides.items()}
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def _section_text(section, body):
    head, _, leaf = section.rpartition('\n')
    head = head.rstrip(':')
    indent = '  ' * (head.count('\n') + 1) if head else ''
    top = f'{head}:\n' if head else ''
    return f"{top}{indent}'{leaf.strip()}':\n{indent}  ros__parameters:\n" + ''.join(
        f'{indent}    {line}\n' for line in body)


def test_section_matching_and_scalar_typing_agree_with_rclpy(tmp_path, ros_isolation):
    path = tmp_path / 'p.yaml'
    disagree = []
    for section in SECTIONS:
        path.write_text(_section_text(section, ['a: 1']))
        (name_in_file,) = pf.load(str(path)).keys()
        for name, ns in NAMES:
            fq = f'{ns}/{name}'
            rclpy_applies = 'a' in _rclpy_overrides(path, name, ns, ros_isolation)
            if pf.applies(name_in_file, fq) != rclpy_applies:
                disagree.append((section, fq, rclpy_applies))
    assert not disagree, disagree
    scalars = ['1', '+5', '010', '0x10', '1.', '1e3', '1.5e-3', '.inf', '-.inf', 'nan',
               'yes', 'On', 'TRUE', 'tRue', '"1"', "'true'", '!!str 1', '1_000', '~', 'null',
               'abc']
    path.write_text(_section_text('/pi', [f'v{i}: {s}' for i, s in enumerate(scalars)]))
    ours = {e.name: e.value for e in pf.load(str(path))['/pi']}
    theirs = _rclpy_overrides(path, 'pi', '', ros_isolation)
    assert len(theirs) == len(scalars)
    for key, value in theirs.items():
        mine = ours[key]
        same = (type(mine) is type(value)
                and (mine == value or (mine != mine and value != value)))
        assert same, (scalars[int(key[1:])], mine, value)


def test_check_value_follows_rclpy_range_rules():
    spec = Param('x', 1.0, 'x', min=0.0, max=10.0)
    # Range edges are inclusive within rclpy's rel_tol 1e-6 (Node.PARAM_REL_TOL).
    assert pf.check_value(spec, 10.0 * (1 + 0.5e-6)) == ''
    assert 'in [0, 10]' in pf.check_value(spec, 10.0 * (1 + 2e-6))
    assert pf.check_value(spec, 0.0) == ''
    assert 'bool' in pf.check_value(Param('b', True, 'b'), 1)
    # A bool is not an integer here, though Python says it is.
    assert 'integer' in pf.check_value(Param('i', 3, 'i', min=0, max=5), True)


@pytest.mark.parametrize('argv,files', [
    (['n', '--ros-args', '--params-file', 'a.yaml', '-p', 'x:=1', '--', '--params-file',
      'no.yaml', '--ros-args', '--params-file', 'b.yaml'], ['a.yaml', 'b.yaml']),
    (['n', '--params-file', 'no.yaml'], []),
])
def test_only_ros_args_params_files_are_read(argv, files):
    assert pf.ros_args_files(argv) == files


def _node_specs(node):
    import importlib
    mod = importlib.import_module(f'piezo_flapper_ros.nodes.{node}')
    if node == 'plant_simulator':
        return mod.MODEL_SPECS + mod.RUN_SPECS
    return mod.SPECS


@pytest.mark.parametrize('node', ['plant_simulator', 'reference_generator',
                                  'bouc_wen_compensator', 'pi_controller',
                                  'hysteresis_analyzer', 'hardware_bridge'])
def test_shipped_config_file_passes_the_check_for_its_node(node):
    # config/<node>.yaml is what `--params-file` users start from: every key must be one
    # the node declares, every value of its type and inside its range (the checker a
    # node runs at start-up), so the file never ends a node with status 2.
    path = os.path.join(ROOT, 'config', f'{node}.yaml')
    specs = {s.name: s for s in _node_specs(node)}
    check = pf.Check(['x', '--ros-args', '--params-file', path])
    check.check_specs(f'/{node}', list(specs.values()))
    entries = check.entries(f'/{node}')
    assert entries
    assert sorted(e.name for e in entries if e.name not in specs) == []
    if node == 'hardware_bridge':
        # Generated from the specs: every parameter, at its default.
        assert {e.name: e.value for e in entries} == {n: s.default for n, s in specs.items()}
