"""A real-time target emulator: the plant model behind the bridge protocol, over UDP.

It answers the way the thesis's CompactRIO loop would (Section 3.6): a fixed-rate loop
that, at each tick, applies the newest AO command received (flagging the sample late
unless that command answers the previous sample; none: the last one is held), steps the
plant one period, samples the AI channels and sends them to the host. Its own watchdog
drives AO to safe_voltage when the host goes silent. Faults can be injected on its side,
seeded: dropped, duplicated and reordered samples and dropped commands. No ROS here:

    python -m piezo_flapper_ros.cli.target_emulator --key-file bridge.key --port 15230 --rate 1000

It is the last line of defence before the amplifier, whatever reaches its port: only
packets the bound host sealed with the shared key are heard (protocol.TargetEnd), a
command outside [v_min, v_max] or non-finite is refused, the AO never moves faster than
its own slew limit, and an error in a tick is counted and the AO made safe, never the
end of the loop (docs/protocol.md, "Threat model").

The plant is not stepped before the host first asks for samples (the stack is at rest
at 0 V, so nothing physical is lost), which makes a seeded run draw the same sensor noise
from its first sample on as plant_simulator does.
"""

import math
import random
import select
import socket
import threading
import time

from . import protocol as P
from .target_config import TargetConfig
from ..core.plant import Plant, PlantParams


class TargetEmulator:
    """The emulated target: bind on construction, loop in run() until stop() or a deadline."""

    def __init__(self, config=None, plant_params=None):
        self.config = config or TargetConfig()
        bad = self.config.problems()
        if bad:
            raise ValueError('target configuration: ' + '; '.join(bad))
        self.plant = Plant(plant_params or PlantParams())
        self.scaling = self.config.scaling
        self.period_ns = int(round(1e9 / self.config.rate_hz))
        self.dt = self.period_ns * 1e-9
        self.link = P.TargetEnd(self.config.key)
        self.session = self.link.session
        sc = self.scaling
        self.ao_min = sc.ao_from_piezo(self.config.v_min)
        self.ao_max = sc.ao_from_piezo(self.config.v_max)
        self.safe_ao = min(max(sc.ao_from_piezo(self.config.safe_voltage), self.ao_min),
                           self.ao_max)
        # 1e-9 relative slack: the bridge slew-limits in piezo volts, the round trip to
        # AO volts must not make its steps look a rounding error too long.
        self.ao_room = self.config.slew_v_per_s / sc.amp_gain * self.dt * (1.0 + 1e-9)
        self._last_challenge_ns = None
        self.lock = threading.Lock()      # plant parameters and fault settings set live
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((self.config.host, self.config.port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self._stop = threading.Event()
        # Separate streams: how many commands arrive must not move the sample faults.
        seed = self.config.faults.seed
        self._rng = random.Random(f'{seed}/samples')
        self._cmd_rng = random.Random(f'{seed}/commands')
        self._reset_state()

    def _reset_state(self):
        self.counts = {name: 0 for name in P.TARGET_COUNTERS}
        self.link.counts = self.counts      # its refusals are the target's counters
        self.commands = P.SequenceTracker()
        self.last_host_ns = None
        self.streaming = False
        self.safe = False
        self.stepping = False            # the plant is frozen until the first stream
        self.seq = 0                     # index of the next tick's sample
        self.ao = min(max(self.scaling.ao_from_piezo(0.0), self.ao_min), self.ao_max)
        self.applied_answers = P.NO_SEQ
        self.pending = {}                # answers -> (ao, received ns)
        self.sent_ns = {}                # sample seq -> send time, for latencies
        self.held = None                 # (seq, datagram) held back for reordering
        self.last_sent_seq = None
        self.stream_start = False
        self.hb_seq = 0
        # (seq, t_ns, on time, answers of the AO in force, AO volts) when record_ticks
        self.ticks = []
        self.command_latencies = []      # ns from a sample to its command, when record_ticks

    # -- life cycle -------------------------------------------------------------------
    def stop(self):
        """Ask run() to return (thread-safe, signal-safe)."""
        self._stop.set()

    def close(self):
        self.sock.close()

    def run(self, duration_s=None):
        """Run the real-time loop until stop() (or duration_s of wall time) and return counts."""
        now = time.monotonic_ns()
        end = now + int(duration_s * 1e9) if duration_s else None
        next_tick = now + self.period_ns
        next_hb = now
        skipped = False
        while not self._stop.is_set():
            now = time.monotonic_ns()
            if end is not None and now >= end:
                break
            if now >= next_tick:
                self._guarded(self._tick, now, overrun=skipped)
                skipped = False
                next_tick += self.period_ns
                if next_tick <= now:
                    # Fell behind (the host OS, not the loop): skip the missed ticks, as an
                    # rcl timer does, rather than fire them back to back where no command
                    # could answer them; the emulated time is the tick count.
                    missed = (now - next_tick) // self.period_ns + 1
                    next_tick += missed * self.period_ns
                    self.counts['overruns'] += missed
                    skipped = True
                continue
            if now >= next_hb:
                self._guarded(self._heartbeat, now)
                next_hb = now + int(self.config.heartbeat_period_s * 1e9)
            wait = (min(next_tick, next_hb) - now) * 1e-9
            try:
                ready, _, _ = select.select([self.sock], [], [], max(wait, 0.0))
            except InterruptedError:
                continue
            if ready:
                self._drain()
        self._flush_held()
        return dict(self.counts)

    def _guarded(self, step, *args, **kw):
        """Run one step of the loop; an error in it is counted and makes the AO safe.

        Whatever a packet or a bug does, the loop goes on: the stack is driven to
        safe_voltage (in one step: the state that made the error is not trusted) and
        the watchdog and the next ticks still run.
        """
        try:
            step(*args, **kw)
        except Exception:   # noqa: BLE001 - the loop must outlive any single tick
            self.counts['tick_errors'] += 1
            try:
                self._end_stream()
            except Exception:   # noqa: BLE001
                pass
            self.ao = self.safe_ao
            if step == self._tick:
                self.seq = (self.seq + 1) & 0xFFFFFFFF

    # -- receiving --------------------------------------------------------------------
    def _drain(self):
        while True:
            try:
                data, addr = self.sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                # ICMP port unreachable from a host that went away: nothing to read.
                return
            self._guarded(self._on_datagram, data, addr)

    def _on_datagram(self, data, addr):
        now = time.monotonic_ns()
        silent = self.last_host_ns is None or \
            now - self.last_host_ns > self.config.host_timeout_s * 1e9
        before = self.link.host_session
        pkt = self.link.open(data, addr, host_silent=silent)
        if self.link.host_session != before:
            # A new host session: its own sequence numbers, no state of the last one.
            self.commands.reset()
            self.pending.clear()
            if self.streaming:
                self._end_stream()
        if self.link.challenge_due is not None:
            self._send_challenge(now)
        if pkt is None:
            return
        if isinstance(pkt, P.Command):
            self._on_command(pkt, addr, now)
        elif isinstance(pkt, P.Heartbeat):
            self._on_host_heartbeat(pkt, addr, now)
        else:
            self.counts['bad_packets'] += 1

    def _send_challenge(self, now):
        # At most one every 5 ms: a flood of replayed packets gets no flood back.
        addr, session = self.link.challenge_due
        self.link.challenge_due = None
        if self._last_challenge_ns is not None and now - self._last_challenge_ns < 5_000_000:
            return
        self._last_challenge_ns = now
        hb = P.Heartbeat(seq=self.hb_seq, t_ns=now, state=self._state(),
                         rate_hz=self.config.rate_hz, flags=self._safe_flag())
        self.hb_seq += 1
        try:
            self.sock.sendto(self.link.seal(hb, peer=session), addr)
        except OSError:
            pass

    def _heard_host(self, addr, now):
        self.last_host_ns = now
        if self.safe:
            self.safe = False

    def _on_host_heartbeat(self, hb, addr, now):
        self._heard_host(addr, now)
        if hb.state == P.STATE_RUN and not self.streaming:
            self.streaming = True
            self.stream_start = True
            self.commands.reset()
            self.pending.clear()
            self.applied_answers = P.NO_SEQ
        elif hb.state != P.STATE_RUN and self.streaming:
            self._end_stream()

    def _on_command(self, cmd, addr, now):
        with self.lock:
            p_drop = self.config.faults.command_drop
            drop = p_drop > 0.0 and self._cmd_rng.random() < p_drop
        if drop:
            self.counts['injected_command_drop'] += 1
            return
        self._heard_host(addr, now)
        self.counts['commands'] += 1
        verdict = self.commands.accept(cmd.seq)
        self._copy_command_counts()
        if verdict in ('duplicate', 'stale') or not cmd.ao:
            return
        ao = float(cmd.ao[0])
        if not (math.isfinite(ao) and self.ao_min <= ao <= self.ao_max):
            # Never clamped into range: a value out of it says the sender is wrong.
            self.counts['commands_refused'] += 1
            return
        # A command older than the one in force, or answering a sample that has left the
        # window by now, can never be applied.
        if (self.applied_answers != P.NO_SEQ
                and P.seq_diff(cmd.answers, self.applied_answers) <= 0) \
                or P.seq_diff(cmd.answers, self.seq - 1) <= -self.config.command_window:
            self.counts['commands_too_late'] += 1
            return
        self.pending[cmd.answers] = (ao, now)
        if self.config.record_ticks:
            sent = self.sent_ns.get(cmd.answers)
            if sent is not None:
                self.command_latencies.append(now - sent)

    def _copy_command_counts(self):
        c = self.commands
        self.counts['commands_lost'] = max(c.lost, 0)
        self.counts['commands_duplicated'] = c.duplicated
        self.counts['commands_reordered'] = c.reordered

    # -- the tick ---------------------------------------------------------------------
    def _tick(self, now, overrun=False):
        cfg = self.config
        k = self.seq
        flags = P.FLAG_OVERRUN if overrun else 0
        if self.streaming and self.last_host_ns is not None \
                and now - self.last_host_ns > cfg.host_timeout_s * 1e9:
            # The target's own watchdog: the host is gone, make the stack safe.
            self._end_stream()
            self.safe = True
            self.counts['safe_events'] += 1
        latency = 0
        on_time = False
        if self.streaming and not self.stream_start:
            # The newest command that has arrived for one of the last command_window
            # samples; on time only if it answers the sample just before this tick.
            window = cfg.command_window
            ready = [a for a in self.pending if -window < P.seq_diff(a, k - 1) <= 0]
            if ready:
                a = max(ready, key=lambda x: P.seq_diff(x, k - 1))
                ao, rx = self.pending[a]
                if not self._drive_to(ao):
                    flags |= P.FLAG_SLEW_LIMITED
                self.applied_answers = a
                sent = self.sent_ns.get(a)
                latency = rx - sent if sent is not None else 0
                self.pending = {b: c for b, c in self.pending.items()
                                if P.seq_diff(b, a) > 0}
            elif self.pending:
                self.pending = {b: c for b, c in self.pending.items()
                                if P.seq_diff(b, k - 1) > -window}
            on_time = bool(ready) and a == ((k - 1) & 0xFFFFFFFF)
            if on_time:
                self.counts['on_time'] += 1
            else:
                self.counts['late'] += 1
                flags |= P.FLAG_LATE
        elif self.safe or (not self.streaming and self.stepping):
            self._drive_to(self.safe_ao)
        if self.safe:
            flags |= P.FLAG_TARGET_SAFE
        first = self.stream_start and not self.stepping
        if self.stream_start:
            flags |= P.FLAG_STREAM_START
            self.stream_start = False
            self.stepping = True
        if self.stepping and not first:
            with self.lock:
                self.plant.step(self.scaling.piezo_from_ao(self.ao), self.dt)
        self.counts['ticks'] += 1
        if self.streaming:
            o = self.plant.output
            sample = P.Sample(seq=k, t_ns=now, ai=self.scaling.ai_from_signals(
                o.laser, o.strain_gauge, o.v_piezo), ao=(self.ao,),
                applied_answers=self.applied_answers, latency_ns=latency,
                session=self.session, flags=flags)
            self._send_sample(sample, now)
            if cfg.record_ticks:
                self.ticks.append((k, now, int(on_time), self.applied_answers, self.ao))
        self.seq = (k + 1) & 0xFFFFFFFF

    def _drive_to(self, ao):
        """Move the AO to `ao`, at most its slew limit a tick, inside its window.

        Returns whether it got there (False: the slew limit or the window held it short).
        """
        step = min(max(ao - self.ao, -self.ao_room), self.ao_room)
        new = self.ao + step if step != ao - self.ao else ao
        if new != ao:
            self.counts['slew_limited'] += 1
        clamped = min(max(new, self.ao_min), self.ao_max)
        if clamped != new:
            self.counts['ao_clamped'] += 1
        self.ao = clamped
        return clamped == ao

    def _end_stream(self):
        self._flush_held()
        self.streaming = False
        self.pending.clear()

    # -- sending ----------------------------------------------------------------------
    def _sendto(self, data):
        if self.link.host is None:
            return
        try:
            self.sock.sendto(data, self.link.host)
        except OSError:
            pass    # a host that went away; its watchdog counts for us

    def _send_sample(self, sample, now):
        self.counts['streamed'] += 1
        self.sent_ns[sample.seq] = now
        if len(self.sent_ns) > 256:
            floor = sample.seq - 128
            self.sent_ns = {s: t for s, t in self.sent_ns.items() if s > floor}
        data = self.link.seal(sample)
        with self.lock:
            f = self.config.faults
            r = self._rng.random() if (f.drop or f.duplicate or f.reorder) else 1.0
            drop, dup, reorder = f.drop, f.drop + f.duplicate, f.drop + f.duplicate + f.reorder
        if r < drop:
            self.counts['injected_drop'] += 1
            return          # a held sample waits for the next one that is sent
        if r < reorder and r >= dup and self.held is None:
            self.counts['injected_reorder'] += 1
            self.held = (sample.seq, data)
            return
        self._sendto(data)
        if r < dup:
            # The target sends the sample twice (sealed anew): the same datagram twice
            # would be a replay, refused before the bridge's sequence accounting.
            self.counts['injected_duplicate'] += 1
            self._sendto(self.link.seal(sample))
        self.last_sent_seq = sample.seq
        self._flush_held()

    def _flush_held(self):
        if self.held is None:
            return
        seq, data = self.held
        self.held = None
        if self.last_sent_seq is None or P.seq_diff(self.last_sent_seq, seq) < 0:
            # Nothing newer went out before it (end of a stream): it arrives in order.
            self.counts['injected_reorder'] -= 1
        self._sendto(data)
        self.last_sent_seq = seq if self.last_sent_seq is None else self.last_sent_seq

    def _state(self):
        return P.STATE_SAFE if self.safe else (P.STATE_RUN if self.streaming else P.STATE_IDLE)

    def _safe_flag(self):
        return P.FLAG_TARGET_SAFE if self.safe else 0

    def _heartbeat(self, now):
        if self.link.host is None:
            return
        hb = P.Heartbeat(seq=self.hb_seq, t_ns=now, state=self._state(),
                         rate_hz=self.config.rate_hz,
                         counters=tuple(self.counts[n] for n in P.TARGET_COUNTERS),
                         flags=self._safe_flag())
        self.hb_seq += 1
        self._sendto(self.link.seal(hb))

    # -- live settings ----------------------------------------------------------------
    def set_plant_params(self, params):
        """Change the plant model live (keeps its state)."""
        with self.lock:
            self.plant.set_params(params)

    def set_faults(self, faults):
        """Change the injected fault rates live (the RNG stream continues)."""
        bad = faults.problems()
        if bad:
            raise ValueError('; '.join(bad))
        with self.lock:
            self.config.faults = faults
