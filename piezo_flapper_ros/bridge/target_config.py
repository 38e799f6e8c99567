"""What the emulated target is set to: its loop, watchdog, window and injected faults."""

from dataclasses import dataclass, field

from .keys import LinkKey
from .scaling import Scaling
from ..core import thesis

MAX_COMMAND_WINDOW = 1000     # samples


@dataclass
class FaultInjection:
    """Seeded network faults the target adds on its side (probabilities per packet)."""

    drop: float = 0.0            # a sample is not sent
    duplicate: float = 0.0       # a sample is sent twice
    reorder: float = 0.0         # a sample is held back and sent after the next one
    command_drop: float = 0.0    # a received command is thrown away
    seed: int = 0

    def problems(self):
        out = []
        for name in ('drop', 'duplicate', 'reorder', 'command_drop'):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                out.append(f'{name} must be a probability in [0, 1], got {v}')
        if self.drop + self.duplicate + self.reorder > 1.0:
            out.append('drop + duplicate + reorder must not exceed 1 (one fault per sample)')
        return out


@dataclass
class TargetConfig:
    """Settings of the emulated target (SI units; the scaling is docs/protocol.md's)."""

    host: str = '127.0.0.1'
    port: int = 15230                 # 0: any free port (see TargetEmulator.port)
    rate_hz: float = 1000.0
    safe_voltage: float = 0.0         # V at the piezo, applied when the host goes silent
    host_timeout_s: float = 0.2       # no packet from the host for this long -> safe
    heartbeat_period_s: float = 0.05
    # The newest command answering one of the last N samples is applied at a tick, late if
    # it does not answer the sample just before (counted late either way). The default
    # (1000, the most) is plant_simulator's rule: the newest drive received is in force,
    # however late (the bridge forwards none older than its command_timeout_s). 1: only
    # a command answering the sample just sent is applied; a later one is dropped and
    # the last one held, so a controller that falls behind integrates against a plant
    # that does not get its commands.
    command_window: int = MAX_COMMAND_WINDOW
    scaling: Scaling = field(default_factory=Scaling)
    faults: FaultInjection = field(default_factory=FaultInjection)
    record_ticks: bool = False        # keep per-tick (seq, on time, latency) for analysis
    key: LinkKey = None             # the shared key (keys.load_key); required
    # The target's own window and slew limit, at the piezo (V, V/s): the amplifier's
    # -20...+150 V (Section 3.6) and the bridge's default slew limit.
    v_min: float = thesis.AMP_OUTPUT_MIN_V
    v_max: float = thesis.AMP_OUTPUT_MAX_V
    slew_v_per_s: float = 1.0e5

    def problems(self):
        out = list(self.scaling.problems()) + list(self.faults.problems())
        if not isinstance(self.key, LinkKey):
            out.append('no shared key (key file) given')
        if not (thesis.AMP_OUTPUT_MIN_V <= self.v_min < self.v_max
                <= thesis.AMP_OUTPUT_MAX_V):
            out.append(f'v_min < v_max must lie in [{thesis.AMP_OUTPUT_MIN_V:g}, '
                       f'{thesis.AMP_OUTPUT_MAX_V:g}] V, got {self.v_min} and {self.v_max}')
        elif not self.v_min <= self.safe_voltage <= self.v_max:
            out.append(f'safe_voltage {self.safe_voltage} V must lie in [v_min, v_max]')
        if not 1.0 <= self.slew_v_per_s <= thesis.AMP_SLEW_V_PER_S:
            out.append(f'slew limit must be in [1, {thesis.AMP_SLEW_V_PER_S:g}] V/s, got '
                       f'{self.slew_v_per_s}')
        if not 1.0 <= self.rate_hz <= 1e5:
            out.append(f'rate_hz must be in [1, 1e5] Hz, got {self.rate_hz}')
        if not 0 <= self.port <= 65535:
            out.append(f'port must be in [0, 65535], got {self.port}')
        if not 1 <= self.command_window <= MAX_COMMAND_WINDOW:
            out.append(f'command_window must be in [1, {MAX_COMMAND_WINDOW}] samples, got '
                       f'{self.command_window}')
        for name in ('host_timeout_s', 'heartbeat_period_s'):
            if not getattr(self, name) > 0.0:
                out.append(f'{name} must be > 0')
        return out
