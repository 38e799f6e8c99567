"""The suite's own guards: a hung test ends with its stacks instead of holding CI."""

import os
import shutil
import subprocess
import sys
import textwrap

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_TESTS = '''
import ctypes
import time

import pytest


def _deadlock():
    # A deadlock in C code that keeps the GIL (PyDLL does not release it): a mutex
    # locked twice. Signals cannot end it, so pytest-timeout's signal cannot either.
    libc = ctypes.PyDLL(None)
    mutex = ctypes.create_string_buffer(64)
    libc.pthread_mutex_init(mutex, None)
    libc.pthread_mutex_lock(mutex)
    libc.pthread_mutex_lock(mutex)


def test_python_hang():
    time.sleep(60)


def test_after_the_python_hang():
    pass


def test_hang_holding_the_interpreter():
    _deadlock()


@pytest.fixture(scope='module')
def stuck_setup():
    _deadlock()


def test_hang_in_a_module_fixture(stuck_setup):
    pass


def test_never_reached():
    pass
'''


def _suite(tmp_path, *args, hang_s):
    shutil.copy(os.path.join(ROOT, 'test', 'conftest.py'), tmp_path / 'conftest.py')
    shutil.copy(os.path.join(ROOT, 'pytest.ini'), tmp_path / 'pytest.ini')
    (tmp_path / 'test_hangs.py').write_text(textwrap.dedent(_TESTS))
    env = dict(os.environ, PFR_TEST_HANG_S=str(hang_s))
    return subprocess.run([sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider',
                           '-o', 'timeout=2', '--rootdir', str(tmp_path),
                           str(tmp_path / 'test_hangs.py'), *args],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)


def test_a_python_level_hang_fails_that_test_and_the_run_goes_on(tmp_path):
    r = _suite(tmp_path, '-k', 'python_hang', hang_s=60)
    assert r.returncode == 1, r.stdout + r.stderr
    assert '1 failed, 1 passed' in r.stdout, r.stdout
    assert 'Timeout' in r.stdout + r.stderr


@pytest.mark.parametrize('where', ['interpreter', 'module_fixture'])
def test_a_hang_below_python_ends_the_run_with_every_threads_stack(tmp_path, where):
    r = _suite(tmp_path, '-k', f'{where} or never', hang_s=4)
    assert r.returncode != 0
    # The watchdog's dump goes to the real stderr, past pytest's capture, and names the
    # stuck code; the test after it never ran.
    assert 'Timeout (0:00:04)!' in r.stderr, r.stderr
    assert '_deadlock' in r.stderr and ('stuck_setup' in r.stderr) == (where != 'interpreter')
    assert 'passed' not in r.stdout


def test_stale_fast_dds_files_go_and_live_or_older_ones_stay():
    """conftest.remove_stale_shm: what a SIGKILLed node left goes, nothing else.

    Three segments as Fast DDS lays them out (the segment, its `_el` lock file): one
    left unlocked (its owner died), one whose lock is held (a live process), one that
    was there before the run. A port with its mutex, unlocked, and one left without a
    lock file. Only the dead new ones may go.
    """
    import fcntl

    from conftest import remove_stale_shm
    tag = os.urandom(6).hex()
    names = {k: f'fastdds_{k}{tag}{"0" * (15 - len(tag))}' for k in 'abc'}
    port = f'fastdds_port{int(tag[:4], 16) % 90000 + 10000}'
    older = {names['c'], names['c'] + '_el'}
    made = [n + s for n in names.values() for s in ('', '_el')]
    made += [port, port + '_el', f'sem.{port}_mutex']
    # A port left without its lock file (as seen after runs that SIGKILLed nodes).
    lone = f'fastdds_port{int(tag[4:8], 16) % 90000 + 10000}'
    if lone != port:
        made += [lone, f'sem.{lone}_mutex']
    for n in made:
        open(os.path.join('/dev/shm', n), 'w').close()
    before = (set(os.listdir('/dev/shm')) - set(made)) | older
    held = open(os.path.join('/dev/shm', names['b'] + '_el'), 'ab')
    fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        # (flock locks belong to the open file: the one held above blocks this process's
        # own check too, as another process's would.)
        # The dead segment (2 files), port (3) and lone port (2).
        assert remove_stale_shm(before) == (7 if lone != port else 5)
        left = set(os.listdir('/dev/shm'))
        assert not {names['a'], names['a'] + '_el', port, port + '_el',
                    f'sem.{port}_mutex', lone, f'sem.{lone}_mutex'} & left
        # The live and the older ones stayed.
        assert {names['b'], names['b'] + '_el'} | older <= left
    finally:
        held.close()
        for n in made:
            try:
                os.remove(os.path.join('/dev/shm', n))
            except OSError:
                pass


def test_soak_reads_pytest_closing_line_and_slowest_test():
    """scripts/soak.py's per-run line comes from pytest's own summary, as CI prints it."""
    sys.path.insert(0, os.path.join(ROOT, 'scripts'))
    try:
        import soak
    finally:
        sys.path.pop(0)
    log = textwrap.dedent('''\
        ============================= slowest 10 durations =============================
        43.12s call     test/test_multihost.py::test_past_lease
        20.00s call     test/test_faults.py::test_sigkill
        ======= 1 failed, 463 passed, 4 skipped, 2 warnings in 655.20s (0:10:55) =======
        ''')
    counts, slow = soak.summary(log)
    assert counts == {'failed': 1, 'passed': 463, 'skipped': 4}
    assert slow == '43 s test/test_multihost.py::test_past_lease'
    # No closing line (the run died before pytest's summary): nothing counted, so the
    # run is red.
    assert soak.summary('Traceback (most recent call last):\n') == ({}, '')
