"""Child processes die with their parent, set up without running Python between fork and exec."""

import os
import shutil
import subprocess
import sys
import time

import pytest

from piezo_flapper_ros.runner.children import _PRELUDE, die_with_parent

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The middle process: starts the wrapped command, says its pid once it has exec'd,
# waits for a line on stdin, then exits without cleaning anything up.
_MIDDLE = '''
import os, subprocess, sys, time
from piezo_flapper_ros.runner.children import die_with_parent
p = subprocess.Popen(die_with_parent(['sleep', '60'], setpriv=sys.argv[1]))
deadline = time.monotonic() + 20.0
while time.monotonic() < deadline:
    with open(f'/proc/{p.pid}/cmdline', 'rb') as f:
        if f.read().split(b'\\0')[0] == b'sleep':
            break
    time.sleep(0.01)
print(p.pid, flush=True)
sys.stdin.readline()
os._exit(0)
'''


def _dead(pid):
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] == 'Z'
    except FileNotFoundError:
        return True


def _setprivs():
    found = shutil.which('setpriv')
    return ([pytest.param(found, id='setpriv')] if found else []) + \
        [pytest.param('', id='python-prelude')]


@pytest.mark.skipif(not sys.platform.startswith('linux'), reason='prctl is Linux only')
@pytest.mark.parametrize('setpriv', _setprivs())
def test_wrapped_command_lives_with_its_parent_and_is_killed_when_it_exits(setpriv):
    middle = subprocess.Popen([sys.executable, '-c', _MIDDLE, setpriv], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True,
                              env=dict(os.environ, PYTHONPATH=ROOT))
    try:
        line = middle.stdout.readline()
        assert line.strip().isdigit(), f'middle process said {line!r}'
        pid = int(line)
        # The Popen's pid is the command itself (the wrapper exec'd in place), and it
        # runs as long as its parent does.
        time.sleep(0.5)
        assert not _dead(pid)
        middle.stdin.write('\n')
        middle.stdin.flush()
        assert middle.wait(10.0) == 0
        deadline = time.monotonic() + 10.0
        while not _dead(pid) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _dead(pid), f'sleep (pid {pid}) outlived its parent'
    finally:
        if middle.poll() is None:
            middle.kill()
            middle.wait()


def test_prelude_gives_up_when_the_parent_it_was_started_for_is_gone():
    # The parent died before the signal was set: it would never come, so the command
    # must not start. (pid 1 is never this test's pid.)
    marker = subprocess.run([sys.executable, '-c', _PRELUDE, '1', 'echo', 'started'],
                            capture_output=True, text=True, timeout=30)
    assert marker.returncode == 1 and 'started' not in marker.stdout


def test_wrapper_keeps_the_command_and_refuses_an_empty_one():
    argv = die_with_parent(['sleep', 1], setpriv='/usr/bin/setpriv')
    assert argv[-3:] == ['--', 'sleep', '1'] and '--pdeathsig' in argv
    argv = die_with_parent(['sleep', '1'], setpriv='')
    assert argv[-2:] == ['sleep', '1'] and argv[3] == str(os.getpid())
    with pytest.raises(ValueError):
        die_with_parent([])
