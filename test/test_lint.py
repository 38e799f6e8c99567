"""Lint in the ament style: flake8 at 99 columns, pep257 docstrings, a well-formed package.xml."""

import glob
import os
import subprocess
import sys
import xml.etree.ElementTree as ET

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SOURCES = ['piezo_flapper_ros', 'test', 'benchmarks', 'scripts', 'setup.py']


def _run(*args):
    return subprocess.run([sys.executable, '-m', *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)


def test_flake8():
    r = _run('flake8', '--config', 'setup.cfg', *SOURCES)
    assert r.returncode == 0, r.stdout + r.stderr


def test_pep257():
    # ament_pep257's checks, with setup.cfg's [pydocstyle] conventions.
    targets = [p for p in SOURCES if os.path.exists(os.path.join(ROOT, p))]
    r = _run('pydocstyle', '--config', 'setup.cfg', *targets)
    assert r.returncode == 0, r.stdout + r.stderr


def test_package_xml_is_format3_ament_python():
    tree = ET.parse(os.path.join(ROOT, 'package.xml'))
    pkg = tree.getroot()
    assert pkg.tag == 'package' and pkg.get('format') == '3'
    assert pkg.findtext('name') == 'piezo_flapper_ros'
    assert pkg.find('export/build_type').text == 'ament_python'
    deps = {d.text for d in pkg.findall('exec_depend')}
    for key in ('rclpy', 'std_msgs', 'sensor_msgs', 'rosgraph_msgs', 'python3-numpy',
                'python3-scipy', 'python3-rosbags-pip'):
        assert key in deps, key
    assert 'python3-pytest' in {d.text for d in pkg.findall('test_depend')}


def test_versions_agree():
    import piezo_flapper_ros
    tree = ET.parse(os.path.join(ROOT, 'package.xml'))
    with open(os.path.join(ROOT, 'setup.py')) as f:
        setup_text = f.read()
    version = tree.getroot().findtext('version')
    assert version == piezo_flapper_ros.__version__
    assert f"version='{version}'" in setup_text


def test_config_files_are_ros_parameter_files():
    import yaml
    files = glob.glob(os.path.join(ROOT, 'config', '*.yaml'))
    assert files
    for path in files:
        with open(path) as f:
            data = yaml.safe_load(f)
        for node, body in data.items():
            assert set(body) == {'ros__parameters'}, (path, node)
