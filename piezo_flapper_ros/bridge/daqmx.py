"""NI-DAQmx on this host as the bridge's I/O, with the UDP target's semantics."""

import threading
import time

from . import protocol as P


class BackendUnavailable(ValueError):
    """The chosen I/O backend cannot run on this host (said in one sentence)."""


def _first_sentence(error):
    text = ' '.join(str(error).split()) or type(error).__name__
    return text.split('. ')[0].rstrip('.')


class DaqmxLink:
    """NI-DAQmx on this host: a software-timed loop with the target's semantics.

    Each tick writes the AO command answering the previous sample (or holds the last),
    reads the AI channels and hands a protocol Sample to the bridge, exactly as a UDP
    target would. Software timing on a general-purpose OS jitters far more than the
    cRIO's FPGA loop: use it for bench checks, the UDP target for control.
    """

    def __init__(self, ao_channel, ai_channels, rate_hz, on_packet, scaling, safe_voltage):
        try:
            import nidaqmx
            from nidaqmx.system import System
        except ImportError:
            raise BackendUnavailable('backend nidaqmx needs the nidaqmx Python package, which '
                                     'is not installed (pip install nidaqmx).') from None
        try:
            System.local().driver_version
        except Exception as e:   # noqa: BLE001 - DaqNotFoundError and kin, any platform
            raise BackendUnavailable(f'backend nidaqmx cannot reach the NI-DAQmx driver: '
                                     f'{_first_sentence(e)}.') from None
        self.hardware_id = f'nidaqmx:{ao_channel},{ai_channels}'
        self.counts = {}
        self.nidaqmx = nidaqmx
        self.on_packet = on_packet
        self.scaling = scaling
        self.period_ns = int(round(1e9 / rate_hz))
        self.rate_hz = rate_hz
        self.safe_ao = scaling.ao_from_piezo(safe_voltage)
        r = scaling.module_range_v
        try:
            self.ao_task = nidaqmx.Task()
            self.ao_task.ao_channels.add_ao_voltage_chan(ao_channel, min_val=-r, max_val=r)
            self.ai_task = nidaqmx.Task()
            self.ai_task.ai_channels.add_ai_voltage_chan(ai_channels, min_val=-r, max_val=r)
        except Exception as e:   # noqa: BLE001
            raise BackendUnavailable(f'backend nidaqmx could not open {ao_channel} / '
                                     f'{ai_channels}: {_first_sentence(e)}.') from None
        self.session = 1
        self.commands = {}
        self.streaming = False
        self._start = False
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self.thread = threading.Thread(target=self._loop, name='bridge_daqmx', daemon=True)

    def start(self):
        self.thread.start()

    def close(self):
        self._closed.set()
        self.thread.join(1.0)
        try:
            self.ao_task.write(self.safe_ao)
        finally:
            self.ao_task.close()
            self.ai_task.close()

    def send_command(self, answers, ao):
        with self._lock:
            self.commands[answers] = (ao, time.monotonic_ns())

    def send_heartbeat(self, state, rate_hz):
        with self._lock:
            start = state == P.STATE_RUN and not self.streaming
            self.streaming = state == P.STATE_RUN
            if start:
                self._start = True

    def _loop(self):
        seq = 0
        ao = self.safe_ao
        applied = P.NO_SEQ
        sent = {}
        next_t = time.monotonic_ns()
        while not self._closed.is_set():
            next_t += self.period_ns
            delay = next_t - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay * 1e-9)
            now = time.monotonic_ns()
            flags = 0
            latency = 0
            with self._lock:
                streaming, start = self.streaming, self._start
                self._start = False
                cmd = self.commands.pop(seq - 1, None)
                self.commands = {a: c for a, c in self.commands.items() if a >= seq}
            if not streaming:
                ao = self.safe_ao
            elif start:
                flags |= P.FLAG_STREAM_START
            elif cmd is not None:
                ao, applied = cmd[0], seq - 1
                latency = cmd[1] - sent.get(seq - 1, cmd[1])
            else:
                flags |= P.FLAG_LATE
            self.ao_task.write(ao)
            ai = tuple(float(v) for v in self.ai_task.read())
            if streaming:
                sent = {seq: now}
                self.on_packet(P.Sample(seq=seq, t_ns=now, ai=ai, ao=(ao,),
                                        applied_answers=applied, latency_ns=latency,
                                        session=self.session, flags=flags), now)
            seq += 1
