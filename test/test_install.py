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
    r = subprocess.run([sys.executable, '-m', 'pip', 'install', '--no-deps', '--no-index',
                        '--no-build-isolation', '--prefix', str(dest), str(src)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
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
    from piezo_flapper_ros.graph import Client
    found = _find_prefix('piezo_flapper_ros', str(prefix))
    path = os.path.join(found, 'lib', 'piezo_flapper_ros', exe)
    assert os.path.isfile(path) and os.access(path, os.X_OK), path
    name = f'{exe}_under_test'
    param, value = NODES[exe]
    proc = subprocess.Popen([path, '--ros-args', '-r', f'__node:={name}', '-p',
                             f'{param}:={value}'], env=_env(prefix),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    client = Client('install_probe')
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
