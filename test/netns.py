"""Several "hosts" on one Linux machine: network namespaces on a private bridge.

For trying a multi-host deployment (docs/multihost.md) without a lab network::

    with Hosts(2) as (a, b):
        plant = a.popen(['python', '-m', 'piezo_flapper_ros.nodes.plant_simulator'],
                        env=a.ros_env(domain_id=7))
        ...
        a.cut()         # pull host A's cable out of the switch
        a.restore()     # plug it back in

Layout: one namespace holds the switch (a Linux bridge, multicast snooping off, so
multicast floods like on an unmanaged switch); each host is a namespace of its own with
loopback up and one interface ``eth0``, a veth whose other end is a port of the bridge.
Every host gets an address in a private /24 (10.213.0.0/24 by default); a multicast
route is optional (Fast DDS sends its discovery multicast out of each interface by
itself, so it is not needed; see docs/multihost.md). Nothing is created
in, or routed to, the namespace the caller runs in: DDS traffic between the hosts stays
on the veths.

A cut sets the switch port down, so the host's own eth0 loses its carrier but keeps its
address and routes (a pulled cable, not an ``ifdown``); restore brings the port back.

Namespace names are ``pfr-<pid>-<token>-<role>``: concurrent users never collide, and
``clean_leftovers()`` (run by every Hosts on entry) deletes the namespaces of creators
that no longer run, after killing what still runs inside them. Needs root (or
CAP_SYS_ADMIN + CAP_NET_ADMIN) and iproute2; ``unavailable()`` says why not, for a skip.
"""

import ipaddress
import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import time

from piezo_flapper_ros.runner.children import die_with_parent

PREFIX = 'pfr'
DEFAULT_SUBNET = '10.213.0.0/24'
IFNAME = 'eth0'
_NAME_RE = re.compile(rf'^{PREFIX}-(\d+)-[0-9a-f]+-\w+$')


class NetnsError(RuntimeError):
    """An ip(8) command failed; the message has the command and its stderr."""


def _ip(*args, timeout=10.0, check=True):
    cmd = ['ip', *args]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    if check and res.returncode != 0:
        raise NetnsError(f'{" ".join(cmd)}: {res.stderr.strip() or res.returncode}')
    return res


def unavailable():
    """Return why network namespaces cannot be made here, or '' when they can.

    Tries for real (one namespace, added and deleted): being root is not enough in a
    container that denies unshare(CLONE_NEWNET) or has no bridge/veth support.
    """
    if shutil.which('ip') is None:
        return 'iproute2 (ip) is not installed'
    if os.geteuid() != 0:
        return 'network namespaces need root (ip netns add)'
    name = f'{PREFIX}-{os.getpid()}-{secrets.token_hex(3)}-probe'
    try:
        res = _ip('netns', 'add', name, check=False)
        if res.returncode != 0:
            return f'ip netns add failed: {res.stderr.strip()}'
        for args in (('link', 'add', 'br0', 'type', 'bridge'),
                     ('link', 'add', 'v0', 'type', 'veth', 'peer', 'name', 'v1')):
            res = _ip('-n', name, *args, check=False)
            if res.returncode != 0:
                return f'ip {" ".join(args[:4])} failed: {res.stderr.strip()}'
        return ''
    except (OSError, subprocess.SubprocessError) as e:
        return f'ip failed: {e}'
    finally:
        _ip('netns', 'del', name, check=False)


def _pid_alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _list_netns():
    res = _ip('netns', 'list', check=False)
    # Lines are "name" or "name (id: N)".
    return [line.split()[0] for line in res.stdout.splitlines() if line.strip()]


def _kill_netns_pids(name, timeout=5.0):
    """SIGTERM then SIGKILL whatever runs inside namespace ``name`` (ours only)."""
    def pids():
        res = _ip('netns', 'pids', name, check=False)
        return [int(p) for p in res.stdout.split() if p.isdigit()]

    for sig in (signal.SIGTERM, signal.SIGKILL):
        left = pids()
        if not left:
            return
        for pid in left:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + timeout
        while pids() and time.monotonic() < deadline:
            time.sleep(0.05)


def clean_leftovers():
    """Delete the namespaces of earlier Hosts whose creating process is gone.

    Returns the names deleted. Only names of this module's pattern are touched.
    """
    gone = []
    for name in _list_netns():
        m = _NAME_RE.match(name)
        if m is None or _pid_alive(int(m.group(1))):
            continue
        _kill_netns_pids(name)
        if _ip('netns', 'del', name, check=False).returncode == 0:
            gone.append(name)
    return gone


class Host:
    """One namespace host: its address, commands inside it, its cable to the switch."""

    def __init__(self, hosts, index, netns, address, prefixlen):
        self._hosts = hosts
        self.index = index
        self.netns = netns
        self.address = address
        self.prefixlen = prefixlen
        self.port = f'p{index}'          # its cable's end on the switch
        self.procs = []

    def __repr__(self):
        return f'Host({self.netns!r}, {self.address})'

    def command(self, argv):
        """Return argv wrapped to run inside this host (``ip netns exec``)."""
        return ['ip', 'netns', 'exec', self.netns, *argv]

    def run(self, argv, timeout=30.0, **kwargs):
        """Run a command inside this host to completion (subprocess.run, with a timeout)."""
        kwargs.setdefault('capture_output', True)
        kwargs.setdefault('text', True)
        return subprocess.run(self.command(argv), timeout=timeout, check=False, **kwargs)

    def popen(self, argv, **kwargs):
        """Start a command inside this host; stopped by stop_all() / the Hosts teardown.

        ``ip netns exec`` execs the command in place, so the Popen's pid is the command's
        and signals reach it directly. The process is killed if the caller dies.
        """
        kwargs.setdefault('start_new_session', True)
        # A test killed by a timeout must not leave nodes running in a namespace.
        p = subprocess.Popen(die_with_parent(self.command(argv)), **kwargs)
        self.procs.append(p)
        return p

    def stop_all(self, timeout=10.0):
        """SIGINT every process started here, SIGKILL what has not ended by ``timeout``."""
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout
        for p in self.procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.procs = []

    def ros_env(self, domain_id, discovery_range='SUBNET', static_peers=(), base=None,
                udp_only=True):
        """Return the environment a user would set on this host for the graph.

        ``static_peers``: Host objects or addresses put in ROS_STATIC_PEERS (used with
        SUBNET and LOCALHOST, ignored with OFF). ``udp_only`` sets
        FASTDDS_BUILTIN_TRANSPORTS=UDPv4: hosts sharing one kernel share /dev/shm, and
        Fast DDS's shared-memory transport would carry the data past the veths (a cut
        would then cut nothing). ``base``: the environment to start from (os.environ).
        """
        env = dict(os.environ if base is None else base)
        env['ROS_DOMAIN_ID'] = str(int(domain_id))
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = discovery_range
        peers = [p.address if isinstance(p, Host) else str(p) for p in static_peers]
        if peers:
            env['ROS_STATIC_PEERS'] = ';'.join(peers)
        else:
            env.pop('ROS_STATIC_PEERS', None)
        if udp_only:
            env['FASTDDS_BUILTIN_TRANSPORTS'] = 'UDPv4'
        return env

    def cut(self):
        """Pull the cable: the switch port goes down, eth0 here loses its carrier."""
        _ip('-n', self._hosts.switch, 'link', 'set', self.port, 'down')

    def restore(self):
        """Plug the cable back in."""
        _ip('-n', self._hosts.switch, 'link', 'set', self.port, 'up')

    def counters(self):
        """Return eth0's kernel counters here ({'rx_packets': ..., 'tx_bytes': ...})."""
        res = _ip('-n', self.netns, '-s', '-j', 'link', 'show', IFNAME)
        stats = json.loads(res.stdout)[0]['stats64']
        return {f'{d}_{k}': int(v) for d in ('rx', 'tx') for k, v in stats[d].items()}

    def carrier(self):
        """Tell whether eth0 here has a link, i.e. whether the cable is in."""
        res = _ip('-n', self.netns, '-j', 'link', 'show', IFNAME)
        return 'LOWER_UP' in json.loads(res.stdout)[0]['flags']


class Hosts:
    """``n`` namespace hosts on one bridge; a context manager that always tears down.

    ``subnet``: a private IPv4 network of at least n + 2 addresses; host i gets the
    (i+1)-th address. ``multicast_route``: also add 224.0.0.0/4 via eth0 on each host,
    for programs that send multicast without choosing an interface (Fast DDS does not
    need it).
    """

    def __init__(self, n=2, subnet=DEFAULT_SUBNET, multicast_route=False):
        net = ipaddress.ip_network(subnet)
        if not net.is_private or net.version != 4:
            raise ValueError(f'subnet must be a private IPv4 network, got {subnet}')
        if n < 1 or net.num_addresses < n + 2:
            raise ValueError(f'{subnet} has no room for {n} hosts')
        self.n = n
        self.net = net
        self.multicast_route = multicast_route
        self.tag = f'{PREFIX}-{os.getpid()}-{secrets.token_hex(3)}'
        self.switch = f'{self.tag}-sw'
        self.hosts = []
        self._made = []

    def __enter__(self):
        clean_leftovers()
        try:
            self._build()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc):
        self.close()

    def __iter__(self):
        # ``with Hosts(2) as (a, b):`` unpacks the hosts.
        return iter(self.hosts)

    def __getitem__(self, i):
        return self.hosts[i]

    def namespaces(self):
        """Return the names of this set's namespaces that exist now (switch included)."""
        return [n for n in _list_netns() if n.startswith(self.tag + '-')]

    def _add_netns(self, name):
        _ip('netns', 'add', name)
        self._made.append(name)
        _ip('-n', name, 'link', 'set', 'lo', 'up')

    def _build(self):
        self._add_netns(self.switch)
        sw = ('-n', self.switch)
        _ip(*sw, 'link', 'add', 'br0', 'type', 'bridge', 'mcast_snooping', '0')
        _ip(*sw, 'link', 'set', 'br0', 'up')
        addrs = list(self.net.hosts())
        for i in range(self.n):
            netns = f'{self.tag}-h{i}'
            self._add_netns(netns)
            host = Host(self, i, netns, str(addrs[i]), self.net.prefixlen)
            # Made inside the switch namespace with the far end put straight into the
            # host: no interface ever appears in the caller's namespace.
            _ip(*sw, 'link', 'add', host.port, 'type', 'veth', 'peer', 'name', IFNAME,
                'netns', netns)
            _ip(*sw, 'link', 'set', host.port, 'master', 'br0')
            _ip(*sw, 'link', 'set', host.port, 'up')
            hn = ('-n', netns)
            _ip(*hn, 'addr', 'add', f'{host.address}/{host.prefixlen}', 'dev', IFNAME)
            _ip(*hn, 'link', 'set', IFNAME, 'up')
            if self.multicast_route:
                _ip(*hn, 'route', 'add', '224.0.0.0/4', 'dev', IFNAME)
            self.hosts.append(host)
        # A veth has its carrier once both ends are up (the bridge runs no STP, so its
        # ports forward at once).
        deadline = time.monotonic() + 10.0
        while not all(h.carrier() for h in self.hosts):
            if time.monotonic() > deadline:
                raise NetnsError('host links did not come up within 10 s')
            time.sleep(0.02)

    def close(self):
        """Stop the hosts' processes, kill anything left inside, delete the namespaces."""
        for host in self.hosts:
            host.stop_all()
        for name in reversed(self._made):
            _kill_netns_pids(name)
            _ip('netns', 'del', name, check=False)
        self._made = []
        self.hosts = []
