"""The package installs (not editable) and `ros2 run` finds every node under lib/<pkg>/.

ros2cli has no wheel here, so the test does what `ros2 run` does: find the package prefix
through the ament index on AMENT_PREFIX_PATH, run <prefix>/lib/piezo_flapper_ros/<exe>
with --ros-args, and read a parameter back over the node's get_parameters service, as
`ros2 param get` would.
"""

import os
import shutil
import signal
import subprocess
import sys
import sysconfig

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Node executables, and one parameter each to set on the command line and read back.
NODES = {
    'plant_simulator': ('seed', 7),
    'reference_generator': ('frequency_hz', 2.5),
    'bouc_wen_compensator': ('stroke_gain', 0.5),
    'pi_controller': ('kp', 12345.0),
    'hysteresis_analyzer': ('hysteresis_limit_percent', 2.5),
}


@pytest.fixture(scope='module')
def prefix(tmp_path_factory):
    """Install the package into a fresh prefix with plain pip (no dependencies)."""
    dest = tmp_path_factory.mktemp('prefix')
    build = tmp_path_factory.mktemp('src')
    # Build from a copy so the work tree gets no build/ or egg-info.
    src = build / 'src'
    skip = shutil.ignore_patterns('.venv', '.git', 'build', 'out', '__pycache__', '*.egg-info')
    shutil.copytree(ROOT, src, ignore=skip)
    # --ignore-installed: with --prefix alone pip first uninstalls the copy in the
    # running environment (.venv), which the tests after this one would then miss.
    r = subprocess.run([sys.executable, '-m', 'pip', 'install', '--no-deps', '--no-index',
                        '--no-build-isolation', '--ignore-installed', '--prefix', str(dest),
                        str(src)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert 'Uninstalling' not in r.stdout, r.stdout
    return dest


def _find_prefix(package, ament_prefix_path):
    """Resolve a package's prefix the way ament_index / ros2 run do."""
    for p in ament_prefix_path.split(os.pathsep):
        marker = os.path.join(p, 'share', 'ament_index', 'resource_index', 'packages', package)
        if os.path.isfile(marker):
            return p
    return None


def _env(prefix):
    env = dict(os.environ)
    env['AMENT_PREFIX_PATH'] = str(prefix)
    site = sysconfig.get_path('purelib', vars={'base': str(prefix), 'platbase': str(prefix)})
    env['PYTHONPATH'] = site
    return env


def test_ament_index_and_data_files(prefix):
    found = _find_prefix('piezo_flapper_ros', str(prefix))
    assert found == str(prefix)
    share = os.path.join(found, 'share', 'piezo_flapper_ros')
    assert os.path.isfile(os.path.join(share, 'package.xml'))
    for node in NODES:
        assert os.path.isfile(os.path.join(share, 'config', f'{node}.yaml'))


@pytest.mark.parametrize('exe', sorted(NODES))
def test_ros2_run_starts_node_and_param_reads_back(prefix, exe):
    found = _find_prefix('piezo_flapper_ros', str(prefix))
    path = os.path.join(found, 'lib', 'piezo_flapper_ros', exe)
    assert os.path.isfile(path) and os.access(path, os.X_OK), path
    name = f'{exe}_under_test'
    param, value = NODES[exe]
    proc = subprocess.Popen([path, '--ros-args', '-r', f'__node:={name}', '-p',
                             f'{param}:={value}'], env=_env(prefix),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    _reads_back_and_stops(proc, name, param, value, 'install_probe')


def _reads_back_and_stops(proc, name, param, value, probe):
    """The node answers `param` over its parameter service, then ends cleanly on Ctrl-C."""
    from piezo_flapper_ros.runner.graph import Client
    client = Client(probe)
    try:
        got = client.get_parameters(f'/{name}', [param], timeout=30.0)
        assert got[param] == value
        assert proc.poll() is None
    finally:
        client.close()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    # A clean Ctrl-C: the ros2/demos main() returns normally.
    assert proc.returncode == 0, proc.stdout.read().decode(errors='replace')[-2000:]


# -- run from another folder, without the environment a setup script gives -------------
def _bare_env(prefix):
    """The installed copy's PYTHONPATH and PATH only: no AMENT_PREFIX_PATH (issue 21)."""
    env = _env(prefix)
    del env['AMENT_PREFIX_PATH']
    return env


def _run_elsewhere(prefix, tmp_path, exe, *args, timeout=120):
    path = os.path.join(str(prefix), 'bin', exe)
    return subprocess.run([path, *args], cwd=tmp_path, env=_bare_env(prefix),
                          capture_output=True, text=True, timeout=timeout)


def test_campaign_finds_installed_scenarios_without_ament_prefix_path(prefix, tmp_path):
    # The scenario folder is read before any run: a name that matches none of them must
    # end in campaign's own one-line refusal (exit 2), not in ament_index's OSError.
    r = _run_elsewhere(prefix, tmp_path, 'campaign', '--out', 'c', '--only', 'no_such_run')
    assert r.returncode == 2, r.stderr
    assert 'Traceback' not in r.stderr and 'AMENT_PREFIX_PATH' not in r.stderr, r.stderr
    assert r.stderr.strip() == 'campaign: no scenario named no_such_run', r.stderr


def test_experiment_resolves_an_installed_scenario_name(prefix, tmp_path):
    from piezo_flapper_ros.cli import experiment
    code = ('import sys; from piezo_flapper_ros.cli import experiment as e; '
            'print(e.scenario_file(sys.argv[1]))')
    r = subprocess.run([sys.executable, '-c', code, 'section44_step'], cwd=tmp_path,
                       env=_bare_env(prefix), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    # The installed copy, under this prefix's share/, not the source tree's.
    want = os.path.join(str(prefix), 'share', 'piezo_flapper_ros', 'config', 'scenarios',
                        'section44_step.yaml')
    assert r.stdout.strip() == want
    r = _run_elsewhere(prefix, tmp_path, 'experiment', 'no_such_run', '--out', 'e')
    assert r.returncode == experiment.EXIT_BAD_INPUT, r.stderr
    assert 'Traceback' not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_graph_finds_installed_fastdds_profile(prefix, tmp_path):
    # Without it node processes started by Graph lose the 0.1 s heartbeat (README).
    code = 'from piezo_flapper_ros.runner.graph import fastdds_profile; print(fastdds_profile())'
    r = subprocess.run([sys.executable, '-c', code], cwd=tmp_path, env=_bare_env(prefix),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == os.path.join(str(prefix), 'share', 'piezo_flapper_ros',
                                            'config', 'fastdds_profile.xml')


@pytest.mark.parametrize('exe,args,code', [
    ('design_check', (), 0),              # the analytic check of Table 5 / Table 6 passes
    ('analyze', ('no_bag',), 2),          # bad input: one line, exit 2 (docs)
    ('identify', ('no_bag', '--out', 'p.yaml'), 2),
    ('tune', ('--model', 'no_model.yaml', '--out', 'g.yaml'), 2),
    ('load_params', ('no_params.yaml',), 2),
])
def test_tools_run_elsewhere_without_ament_prefix_path(prefix, tmp_path, exe, args, code):
    r = _run_elsewhere(prefix, tmp_path, exe, *args)
    assert r.returncode == code, r.stdout + r.stderr
    assert 'Traceback' not in r.stderr, r.stderr


@pytest.mark.parametrize('exe', sorted(NODES))
def test_node_starts_elsewhere_without_ament_prefix_path(prefix, tmp_path, exe):
    path = os.path.join(str(prefix), 'lib', 'piezo_flapper_ros', exe)
    name = f'{exe}_elsewhere'
    param, value = NODES[exe]
    proc = subprocess.Popen([path, '--ros-args', '-r', f'__node:={name}', '-p',
                             f'{param}:={value}'], cwd=tmp_path, env=_bare_env(prefix),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    _reads_back_and_stops(proc, name, param, value, 'elsewhere_probe')
