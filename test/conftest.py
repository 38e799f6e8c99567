"""Test isolation: every test gets its own ROS_DOMAIN_ID and loopback-only discovery."""

import fcntl
import os

import pytest

_LOCK_DIR = '/tmp/piezo_flapper_ros_domains'
# Fast DDS maps a domain to UDP ports; 1..101 is the range that stays below the
# ephemeral ports on Linux. 0 is left to whatever else runs on the machine.
_DOMAINS = range(1, 102)


def _claim_domain():
    """Hold an flock on one domain id so concurrent pytest runs never share one."""
    os.makedirs(_LOCK_DIR, exist_ok=True)
    start = os.getpid() % len(_DOMAINS)
    for i in range(len(_DOMAINS)):
        domain = _DOMAINS[(start + i) % len(_DOMAINS)]
        f = open(os.path.join(_LOCK_DIR, f'{domain}.lock'), 'w')
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        return domain, f
    raise RuntimeError('no free ROS_DOMAIN_ID in 1..101')


@pytest.fixture(autouse=True)
def ros_isolation(monkeypatch):
    """Give this test a domain nobody else uses, and keep discovery on loopback."""
    domain, lock = _claim_domain()
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.delenv('ROS_STATIC_PEERS', raising=False)
    try:
        yield domain
    finally:
        lock.close()
