"""Every tool and node against every kind of bad input: one line, exit 2, no hang (issue 22).

Each tool's main() runs in a forked child of this process (its imports are paid once),
with stdout and stderr of its own and a deadline: a child still running at the deadline
is a hang and is killed. Nodes run as real processes (`python -m`), since their
--params-file is read before rclpy starts. The statuses are those of docs/faults.md.
"""

import importlib
import os
import select
import signal
import subprocess
import sys
import time
import traceback

import pytest

from piezo_flapper_ros.bag.recorder import typestore, write_bag
from piezo_flapper_ros.executables import EXECUTABLES

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEADLINE_S = 120.0      # generous: nothing here should wait at all; past it is a hang
BAD_INPUT = 2           # docs/faults.md: every tool's status for bad input


def run_forked(module, argv):
    """Run the tool `module`'s main(argv) in a fork; return (status, stderr, stdout text)."""
    main = importlib.import_module(EXECUTABLES[module]).main
    err_r, err_w = os.pipe()
    out_r, out_w = os.pipe()
    pid = os.fork()
    if pid == 0:    # the child: as the console script would run, traceback included
        code = 1
        try:
            os.close(err_r)
            os.close(out_r)
            sys.stderr = os.fdopen(err_w, 'w')
            sys.stdout = os.fdopen(out_w, 'w')
            code = main(list(argv))
            code = 0 if code is None else code
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            if not isinstance(e.code, (int, type(None))):
                print(e.code, file=sys.stderr)
        except BaseException:   # noqa: BLE001 - the interpreter would print this
            traceback.print_exc()
            code = 1
        finally:
            sys.stderr.flush()
            sys.stdout.flush()
            os._exit(code)
    os.close(err_w)
    os.close(out_w)
    chunks = {err_r: [], out_r: []}
    open_fds = [err_r, out_r]
    deadline = time.monotonic() + DEADLINE_S
    while open_fds:
        left = deadline - time.monotonic()
        if left <= 0:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            for fd in (err_r, out_r):
                os.close(fd)
            pytest.fail(f'{module} {argv}: still running after {DEADLINE_S} s (a hang)')
        ready, _, _ = select.select(open_fds, [], [], left)
        for fd in ready:
            data = os.read(fd, 65536)
            if data:
                chunks[fd].append(data)
            else:
                open_fds.remove(fd)
                os.close(fd)
    _, status = os.waitpid(pid, 0)
    text = {fd: b''.join(c).decode('utf-8', 'replace') for fd, c in chunks.items()}
    return os.waitstatus_to_exitcode(status), text[err_r], text[out_r]


# ------------------------------------------------------------------ bad files

def yaml_cases(d):
    """{case: path} of files no YAML-reading tool may take."""
    d.mkdir()
    cases = {}
    for name, data in (('malformed YAML', b'a: [1, 2\n'),
                       ('not UTF-8', b'\xff\xfekp: \x80\x81\n'),
                       ('empty', b''),
                       ('comments only', b'# nothing\n'),
                       ('a list', b'- 1\n- 2\n')):
        p = d / (name.replace(' ', '_') + '.yaml')
        p.write_bytes(data)
        cases[name] = str(p)
    fifo = d / 'fifo.yaml'
    os.mkfifo(fifo)
    cases['FIFO'] = str(fifo)
    cases['/dev/zero'] = '/dev/zero'
    (d / 'dir.yaml').mkdir()
    cases['directory'] = str(d / 'dir.yaml')
    cases['missing'] = str(d / 'none.yaml')
    return cases


def bag_cases(d):
    """{case: path} of bags no bag-reading tool may take."""
    d.mkdir()
    store = typestore()
    cases = {}
    string = store.types['std_msgs/msg/String']
    write_bag(d / 'chatter', {'/chatter': 'std_msgs/msg/String'},
              [('/chatter', 1000, bytes(store.serialize_cdr(string(data='hi'),
                                                            'std_msgs/msg/String')))])
    cases['bag of other topics'] = str(d / 'chatter')
    f64 = store.types['std_msgs/msg/Float64']
    write_bag(d / 'f64', {'/measurement': 'std_msgs/msg/Float64'},
              [('/measurement', 1000, bytes(store.serialize_cdr(f64(data=1.0),
                                                                'std_msgs/msg/Float64')))])
    cases['measurement of another type'] = str(d / 'f64')
    for name, data in (('metadata not UTF-8', b'\xff\xfe\x80\n'),
                       ('metadata malformed', b'rosbag2_bagfile_information: [1\n')):
        b = d / name.replace(' ', '_')
        b.mkdir()
        (b / 'metadata.yaml').write_bytes(data)
        cases[name] = str(b)
    b = d / 'fifo_meta'
    b.mkdir()
    os.mkfifo(b / 'metadata.yaml')
    cases['FIFO metadata.yaml'] = str(b)
    b = d / 'fifo_mcap'
    b.mkdir()
    os.mkfifo(b / 'fifo_mcap.mcap')
    cases['FIFO .mcap'] = str(b)
    os.mkfifo(d / 'x.mcap')
    cases['FIFO as the bag'] = str(d / 'x.mcap')
    cases['/dev/zero'] = '/dev/zero'
    (d / 'empty.mcap').write_bytes(b'')
    cases['empty file'] = str(d / 'empty.mcap')
    cases['missing'] = str(d / 'nowhere')
    return cases


def assert_one_line(tool, case, status, err, expected=BAD_INPUT):
    assert 'Traceback' not in err, (tool, case, err)
    assert status == expected, (tool, case, status, err)
    assert err.count('\n') == 1 and err.endswith('\n'), (tool, case, err)
    assert err.startswith(f'{tool}: '), (tool, case, err)


def test_yaml_reading_tools_refuse_every_bad_file(tmp_path):
    cases = yaml_cases(tmp_path / 'in')
    tools = {
        'design_check': lambda f: ['--params', f],
        'load_params': lambda f: [f, '--timeout', '1'],
        'tune': lambda f: ['--model', f, '--out', str(tmp_path / 'gains.yaml')],
        'experiment': lambda f: [f, '--out', str(tmp_path / 'out')],
    }
    seen = {}
    for tool, argv in tools.items():
        for case, path in cases.items():
            status, err, _ = run_forked(tool, argv(path))
            assert_one_line(tool, case, status, err)
            seen[(tool, case)] = err.strip()
    # Nothing was written for a refused input.
    assert not (tmp_path / 'gains.yaml').exists() and not (tmp_path / 'out').exists()
    # The reason names the kind of file, not a decoder's or a parser's internals.
    for tool in tools:
        assert 'a FIFO, not a regular file' in seen[(tool, 'FIFO')], seen[(tool, 'FIFO')]
        assert 'a character device' in seen[(tool, '/dev/zero')]
        assert 'a directory' in seen[(tool, 'directory')]
        assert 'not UTF-8 text' in seen[(tool, 'not UTF-8')], seen[(tool, 'not UTF-8')]
        assert 'empty' in seen[(tool, 'empty')], seen[(tool, 'empty')]


def test_bag_reading_tools_refuse_every_bad_bag(tmp_path):
    cases = bag_cases(tmp_path / 'in')
    tools = {
        'analyze': lambda b: [b, '--out', str(tmp_path / 'report'), '--no-plots'],
        'identify': lambda b: [b, '--out', str(tmp_path / 'params.yaml')],
    }
    for tool, argv in tools.items():
        for case, path in cases.items():
            status, err, _ = run_forked(tool, argv(path))
            assert_one_line(tool, case, status, err)
            if 'FIFO' in case:
                assert 'a FIFO, not a regular file' in err, (tool, case, err)
    assert not (tmp_path / 'params.yaml').exists()


def test_campaign_refuses_a_folder_of_bad_scenarios(tmp_path):
    for case, path in yaml_cases(tmp_path / 'in').items():
        if case in ('missing', '/dev/zero'):
            continue        # not something a folder holds
        folder = tmp_path / case.replace(' ', '_').replace('/', '_')
        folder.mkdir()
        os.rename(path, folder / 'x.yaml')
        status, err, _ = run_forked('campaign', ['--scenarios', str(folder), '--out',
                                                 str(tmp_path / 'out')])
        assert_one_line('campaign', case, status, err)
    status, err, _ = run_forked('campaign', ['--scenarios', str(tmp_path / 'nowhere'),
                                             '--out', str(tmp_path / 'out')])
    assert_one_line('campaign', 'missing folder', status, err)


def test_names_from_outside_are_checked_before_use(tmp_path):
    folder = os.path.join(ROOT, 'config', 'scenarios')
    text = open(os.path.join(folder, sorted(os.listdir(folder))[0])).read()
    name_line = next(line for line in text.splitlines() if line.startswith('name:'))
    for bad in ('../escape', '.hidden', 'a/b', 'x y'):
        p = tmp_path / 'bad.yaml'
        p.write_text(text.replace(name_line, f'name: "{bad}"'))
        status, err, _ = run_forked('experiment', [str(p), '--out', str(tmp_path / 'out')])
        assert_one_line('experiment', bad, status, err)
        assert 'expected 1-100 letters' in err, err
    # An installed scenario's name is a name, not a path.
    status, err, _ = run_forked('experiment', ['x y', '--out', str(tmp_path / 'out')])
    assert_one_line('experiment', 'installed name', status, err)
    # Namespaces given on the command line become YAML keys and topic names.
    bags = bag_cases(tmp_path / 'bags')
    for tool, argv in (
            ('identify', [bags['bag of other topics'], '--out', str(tmp_path / 'p.yaml'),
                          '--target', 'a b']),
            ('identify', [bags['bag of other topics'], '--out', str(tmp_path / 'p.yaml'),
                          '--namespace', '../x']),
            ('tune', ['--out', str(tmp_path / 'g.yaml'), '--target', 'x:y']),
            ('analyze', [bags['bag of other topics'], '--namespace', 'a;b', '--no-plots'])):
        status, err, _ = run_forked(tool, argv)
        assert_one_line(tool, argv[-1], status, err)
        assert 'expected a ROS namespace' in err, err
    assert not (tmp_path / 'out').exists() and not (tmp_path / 'g.yaml').exists()


def _node(name, params_file, timeout=DEADLINE_S):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
    try:
        return subprocess.run([sys.executable, '-m', f'piezo_flapper_ros.nodes.{name}',
                               '--ros-args', '--params-file', params_file],
                              capture_output=True, text=True, timeout=timeout, env=env,
                              check=False)
    except subprocess.TimeoutExpired:
        pytest.fail(f'{name} --params-file {params_file}: still running after {timeout} s')


def test_a_node_refuses_every_bad_params_file(tmp_path):
    cases = yaml_cases(tmp_path / 'in')
    bad = tmp_path / 'in' / 'topics.yaml'
    bad.write_text("recorder:\n  ros__parameters:\n    topics: ['measurement', 'a b']\n"
                   "    output: " + str(tmp_path / 'bag') + "\n")
    for case, path in cases.items():
        p = _node('pi_controller', path)
        assert_one_line('pi_controller', case, p.returncode, p.stderr)
        assert p.stdout == ''
    # A string parameter naming topics, from a file: checked before anything subscribes.
    p = _node('recorder', str(bad))
    assert 'Traceback' not in p.stderr and p.returncode == BAD_INPUT, p.stderr
    assert p.stderr.count('\n') == 1 and "topics: 'a b' is not a valid name" in p.stderr
    assert not (tmp_path / 'bag').exists()
