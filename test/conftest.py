"""Test isolation: every test gets its own ROS_DOMAIN_ID and loopback-only discovery.

Under pytest-xdist (scripts/test.sh runs two workers) the domains are claimed across
the workers as across concurrent runs, a test marked `alone` runs while no other test
of the session does, and the controller alone cleans /dev/shm and writes the profile.
"""

import faulthandler
import fcntl
import os
import re
import resource
import shutil
import tempfile
import time

import pytest

_LOCK_DIR = '/tmp/piezo_flapper_ros_domains'
# Fast DDS maps a domain to UDP ports; 1..101 is the range that stays below the
# ephemeral ports on Linux. 0 is left to whatever else runs on the machine.
_DOMAINS = range(1, 102)
# pytest.ini's per-test timeout fails a test that hangs in Python; a hang below it (a
# deadlock in C code that holds the interpreter) would hold CI until its own limit. Past
# this many seconds every thread's stack is written to the real stderr and the run ends.
_HANG_S = float(os.environ.get('PFR_TEST_HANG_S', '450'))


# Where the next test's search for a free domain starts. Each test moves it past the
# domain it took: consecutive tests never share a domain, so whatever a test's processes
# still send while they exit, and whatever shared-memory ports they leave, belongs to a
# domain no test uses again for about a hundred tests.
_next = [os.getpid() % len(_DOMAINS)]


def _claim_domain():
    """Hold an flock on one domain id so concurrent pytest runs never share one."""
    os.makedirs(_LOCK_DIR, exist_ok=True)
    start = _next[0]
    for i in range(len(_DOMAINS)):
        index = (start + i) % len(_DOMAINS)
        domain = _DOMAINS[index]
        f = open(os.path.join(_LOCK_DIR, f'{domain}.lock'), 'w')
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        _next[0] = (index + 1) % len(_DOMAINS)
        return domain, f
    raise RuntimeError('no free ROS_DOMAIN_ID in 1..101')


def _isolate(monkeypatch):
    domain, lock = _claim_domain()
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.delenv('ROS_STATIC_PEERS', raising=False)
    return domain, lock


@pytest.fixture(autouse=True)
def ros_isolation(monkeypatch):
    """Give this test a domain nobody else uses, and keep discovery on loopback."""
    domain, lock = _isolate(monkeypatch)
    try:
        yield domain
    finally:
        lock.close()


@pytest.fixture(scope='module')
def module_ros_isolation():
    """ros_isolation for a module fixture that runs nodes.

    A module fixture is set up before the first test's own fixtures: without this it
    would run in the default domain 0, with the default discovery range.
    """
    with pytest.MonkeyPatch.context() as mp:
        domain, lock = _isolate(mp)
        try:
            yield domain
        finally:
            lock.close()


# Where the suite's time goes, load or not: PFR_TEST_PROFILE=<file> writes each test's
# wall time and the CPU time of this process and its reaped children, slowest first.
_PROFILE = os.environ.get('PFR_TEST_PROFILE')
_profile = []


_stderr_fd = []


def _real_stderr(config):
    """Return a descriptor of the real stderr, outside pytest's capture of fd 2."""
    if not _stderr_fd:
        capman = config.pluginmanager.getplugin('capturemanager')
        if capman is None:
            _stderr_fd.append(os.dup(2))
        else:
            with capman.global_and_fixture_disabled():
                _stderr_fd.append(os.dup(2))
    return _stderr_fd[0]


def _worker(config):
    """Return the xdist worker id ('gw0', ...), or '' in the controller or a plain run."""
    return getattr(config, 'workerinput', {}).get('workerid', '')


# The session's lock files for `alone` tests, made by the controller (or a plain run)
# and inherited by the workers it starts.
_ALONE_ENV = 'PFR_TEST_ALONE_DIR'
_alone_dir = []


def _take_turn(item):
    """Hold this test's turn: shared for most, exclusive for an `alone` test.

    Two flock files: a gate, held briefly (shared) by a test about to start and for the
    whole test (exclusive) by an `alone` one, so that no new test starts once an
    `alone` test waits; and the run lock, shared by running tests, exclusive for the
    `alone` one, which so waits for the tests under way to end. Only in xdist workers.
    """
    folder = os.environ.get(_ALONE_ENV)
    if not _worker(item.config) or not folder:
        return []
    gate = open(os.path.join(folder, 'gate'), 'a')
    run = open(os.path.join(folder, 'run'), 'a')
    if item.get_closest_marker('alone') is not None:
        fcntl.flock(gate, fcntl.LOCK_EX)
        fcntl.flock(run, fcntl.LOCK_EX)
    else:
        fcntl.flock(gate, fcntl.LOCK_SH)
        fcntl.flock(run, fcntl.LOCK_SH)
        fcntl.flock(gate, fcntl.LOCK_UN)
    return [gate, run]


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """End the run with every thread's stack if a test is stuck past _HANG_S.

    Around the whole item, module fixtures it sets up or tears down included; the
    `alone` turn (_take_turn) covers the same span.
    """
    locks = _take_turn(item)
    # A test given a longer limit than pytest.ini's (@pytest.mark.timeout) gets as much
    # more here: pytest-timeout acts first, and only this one below Python.
    limit = item.get_closest_marker('timeout')
    hang_s = max(_HANG_S, 1.5 * float(limit.args[0])) if limit and limit.args else _HANG_S
    # faulthandler's watchdog is a C thread: it acts even when Python cannot.
    faulthandler.dump_traceback_later(hang_s, exit=True, file=_real_stderr(item.config))
    wall, cpu = time.monotonic(), _cpu_s() if _PROFILE else 0.0
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()
        if _PROFILE:
            _profile.append((time.monotonic() - wall, _cpu_s() - cpu, item.nodeid))
        for f in locks:
            f.close()


# Fast DDS shared-memory files: a segment or port is in use while its lock file
# (`_el`/`_sl`) is flocked by a live process; a SIGKILLed node leaves them unlocked.
_SHM = '/dev/shm'
_SHM_LOCK = re.compile(r'^fastdds_(?:[0-9a-z]{16}|port\d{1,5})_[es]l$')
_SHM_PORT = re.compile(r'^fastdds_port\d{1,5}$')
_shm_before = set()


def _shm_names():
    try:
        return set(os.listdir(_SHM))
    except OSError:
        return set()


def _unlocked(path):
    try:
        with open(path, 'ab') as f:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:
        return False


def remove_stale_shm(before):
    """Remove the unlocked Fast DDS files not in `before`; return how many went.

    Only files that appeared since `before` was taken, and only those no live process
    holds (a lock file not flocked, or a port left without one): what the suite's
    killed nodes left, never another program's.
    """
    removed = 0
    now = _shm_names()
    for name in sorted(now - before):
        if _SHM_PORT.match(name) and not {name + '_el', name + '_sl'} & now:
            # A port whose lock file is gone already (seen: 147 of them after runs that
            # SIGKILLed nodes): nobody can hold it.
            name += '_el'
        elif not _SHM_LOCK.match(name) or not _unlocked(os.path.join(_SHM, name)):
            continue
        base = name[:-3]
        for victim in (base, name, f'sem.{base}_mutex'):
            if victim in before:
                continue
            try:
                os.remove(os.path.join(_SHM, victim))
                removed += 1
            except OSError:
                pass
    return removed


# The order files are handed to the workers (scripts/test.sh keeps it with
# --no-loadscope-reorder): under --dist loadfile a worker takes whole files, so the
# longest go first and the short ones fill in at the end (longest first); a long file
# handed out last would run on alone at the end. Longest first as measured with one core
# busy (docs/testing.md). The files of `alone` tests go last: an `alone` test waits for
# the other worker's test under way, which at the end is a short one or none.
LONGEST_FIRST = ('test_thesis_core.py', 'test_campaign.py', 'test_identification.py',
                 'test_beyond_thesis_graph.py', 'test_graph.py', 'test_bag_recorder.py',
                 'test_install.py', 'test_multihost.py', 'test_faults.py',
                 'test_robustness.py', 'test_tuning.py', 'test_shutdown.py',
                 'test_adaptive.py', 'test_drive_select.py')
ALONE_LAST = ('test_bridge_adversarial.py', 'test_bridge_target_trust.py',
              'test_hardware_bridge.py', 'test_hardware_bridge_faults.py', 'test_realtime.py',
              'test_lockstep_watchdog.py')


def _file_rank(item):
    name = os.path.basename(str(item.path))
    if name in LONGEST_FIRST:
        return (0, LONGEST_FIRST.index(name))
    if name in ALONE_LAST:
        return (2, ALONE_LAST.index(name))
    return (1, 0)


def pytest_collection_modifyitems(config, items):
    # A stable sort on the file alone: each file's tests keep their order, and the
    # files not named keep theirs.
    items.sort(key=_file_rank)


def pytest_configure(config):
    # Only when workers will be started (-n): a plain run has nobody to wait for.
    if not _worker(config) and getattr(config.option, 'numprocesses', None):
        _alone_dir.append(tempfile.mkdtemp(prefix='pfr-alone-'))
        os.environ[_ALONE_ENV] = _alone_dir[0]


def pytest_sessionstart(session):
    _shm_before.update(_shm_names())


def pytest_sessionfinish(session, exitstatus):
    if _worker(session.config):
        # To the controller with the worker's last message (pytest_testnodedown).
        session.config.workeroutput['pfr_profile'] = list(_profile)
    else:
        # The controller ends after its workers: a worker's cleanup could take the
        # files of a node the other worker is just starting.
        remove_stale_shm(_shm_before)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    """Take a finished xdist worker's profile rows (the controller writes them all)."""
    _profile.extend(tuple(row) for row in getattr(node, 'workeroutput', {}).get(
        'pfr_profile', ()))


# Seconds per test file (its tests' setup, call and teardown, module fixtures included),
# after --durations: where the suite's time goes, in every CI log. Under xdist the
# controller receives every worker's reports.
_file_s = {}


def pytest_runtest_logreport(report):
    path = report.nodeid.split('::', 1)[0]
    _file_s[path] = _file_s.get(path, 0.0) + report.duration


@pytest.hookimpl(trylast=True)
def pytest_terminal_summary(terminalreporter):
    if not _file_s or _worker(terminalreporter.config):
        return
    terminalreporter.write_sep('=', 'seconds per test file (setup, call and teardown)')
    for path, s in sorted(_file_s.items(), key=lambda kv: -kv[1]):
        terminalreporter.write_line(f'{s:8.1f}  {path}')


def _cpu_s():
    me, kids = (resource.getrusage(w) for w in (resource.RUSAGE_SELF,
                                                resource.RUSAGE_CHILDREN))
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def pytest_unconfigure(config):
    for folder in _alone_dir:
        shutil.rmtree(folder, ignore_errors=True)
    if _PROFILE and _profile and not _worker(config):
        with open(_PROFILE, 'w') as f:
            f.write('wall_s\tcpu_s\ttest\n')
            for wall, cpu, name in sorted(_profile, reverse=True):
                f.write(f'{wall:.2f}\t{cpu:.2f}\t{name}\n')
