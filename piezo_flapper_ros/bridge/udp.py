"""The host end of the bridge protocol over UDP: one connected socket, a receive thread."""

import socket
import threading
import time

from . import protocol as P


class UdpLink:
    """The host end of docs/protocol.md: one connected socket, a receive thread.

    The socket is bound to the address of the interface that routes to the target (never
    0.0.0.0) and connected to (host, port): the kernel hands it datagrams from the
    target's address only. protocol.HostEnd seals what goes out and screens what comes
    in; on_packet sees only packets it accepted.
    """

    hardware_id = 'udp'

    def __init__(self, host, port, local_port, on_packet, key):
        try:
            ip = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
        except (OSError, UnicodeError, ValueError) as e:
            raise ValueError(f'target_host {host!r} does not resolve to an IPv4 address: '
                             f'{getattr(e, "strerror", None) or e}') from None
        self.addr = (ip, port)
        self.hardware_id = f'udp://{host}:{port}'
        self.on_packet = on_packet
        self.end = P.HostEnd(key)
        self.session = self.end.session
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.local_ip = route_source(ip, port)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self.sock.bind((self.local_ip, local_port))
            self.sock.connect(self.addr)
        except OSError as e:
            self.sock.close()
            raise ValueError(f'cannot open the link to {ip}:{port} from local port '
                             f'{local_port}: {e.strerror}') from None
        self.local_port = self.sock.getsockname()[1]
        self.sock.settimeout(0.05)
        self._hb_seq = 0
        self._seq = 0
        self._last_hb = None        # (state, rate) of the newest heartbeat sent
        self._send_lock = threading.Lock()
        self._closed = threading.Event()
        self.errors = 0
        self.thread = threading.Thread(target=self._receive, name='bridge_rx', daemon=True)

    @property
    def counts(self):
        return self.end.counts

    def start(self):
        self.thread.start()

    def close(self):
        self._closed.set()
        self.thread.join(1.0)
        self.sock.close()

    def _send(self, pkt):
        try:
            self.sock.send(self.end.seal(pkt))
        except OSError:
            # No target listening (ICMP refused) or no route: the liveness check reports it.
            self.errors += 1

    def send_command(self, answers, ao):
        with self._send_lock:
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            self._send(P.Command(seq=self._seq, t_ns=time.monotonic_ns(), answers=answers,
                                 ao=(ao,)))

    def send_heartbeat(self, state, rate_hz):
        with self._send_lock:
            self._last_hb = (state, rate_hz)
            self._hb_seq = (self._hb_seq + 1) & 0xFFFFFFFF
            self._send(P.Heartbeat(seq=self._hb_seq, t_ns=time.monotonic_ns(), state=state,
                                   rate_hz=rate_hz))

    def _receive(self):
        while not self._closed.is_set():
            try:
                data = self.sock.recv(2048)
            except socket.timeout:
                continue
            except OSError:
                # ICMP port unreachable from a dead target arrives as an error on the
                # next receive; nothing else to do but go on listening.
                if self._closed.is_set():
                    return
                self.errors += 1
                time.sleep(0.001)
                continue
            rx_ns = time.monotonic_ns()
            challenge = self.end.challenge
            pkt = self.end.open(data)
            if pkt is None:
                continue
            if self.end.challenge != challenge and self._last_hb is not None:
                # A (re)started target's challenge: say again what we want, carrying it,
                # rather than wait a heartbeat period.
                self.send_heartbeat(*self._last_hb)
            self.on_packet(pkt, rx_ns)


def route_source(ip, port):
    """Return the local address the kernel would send to (ip, port) from."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect((ip, port))       # a route lookup; UDP sends nothing
        return probe.getsockname()[0]
    finally:
        probe.close()
