"""target_emulator's parameters: plant_simulator's model specs and the target's own."""

from ..bridge.target_config import FaultInjection
from ..core import thesis
from .params import Param
from .plant_simulator import MODEL_SPECS

RUN_SPECS = [
    Param('key_file', '', 'Path of the file holding the key shared with the bridge (mode '
          '0600, at least 32 bytes; the key itself is never a parameter)', '',
          'docs/protocol.md, Key handling', read_only=True),
    Param('host', '127.0.0.1', 'Address the target binds', '', '', read_only=True),
    Param('port', 15230, 'UDP port the target listens on', '', 'docs/protocol.md', min=0,
          max=65535, read_only=True),
    Param('control_rate_hz', 1000.0, 'Loop rate of the target', 'Hz',
          'Section 1.4: laser at 1 kHz', min=1.0, max=1e5, read_only=True),
    Param('safe_voltage', 0.0, "Piezo voltage the target's own watchdog applies", 'V',
          'Section 3.6 emergency stop', min=-20.0, max=150.0, read_only=True),
    Param('host_timeout_s', 0.2, 'No packet from the host for this long: go safe', 's', '',
          min=1e-3, max=60.0, read_only=True),
    Param('command_v_min', thesis.AMP_OUTPUT_MIN_V, "Lowest piezo voltage a command may ask "
          "for; the target refuses any below", 'V', 'Section 3.6: -20 V', min=-20.0,
          max=150.0, read_only=True),
    Param('command_v_max', thesis.AMP_OUTPUT_MAX_V, "Highest piezo voltage a command may ask "
          "for; the target refuses any above", 'V', 'Section 3.6: +150 V', min=-20.0,
          max=150.0, read_only=True),
    Param('command_slew_v_per_s', 1.0e5, "The target's own slew limit on the AO it applies",
          'V/s', "the bridge's slew_limit_v_per_s default; amplifier 1.55e6 V/s", min=1.0,
          max=thesis.AMP_SLEW_V_PER_S, read_only=True),
    Param('drop_rate', 0.0, 'Injected: probability a sample is not sent', '', '', min=0.0,
          max=1.0),
    Param('duplicate_rate', 0.0, 'Injected: probability a sample is sent twice', '', '',
          min=0.0, max=1.0),
    Param('reorder_rate', 0.0, 'Injected: probability a sample is sent after the next', '',
          '', min=0.0, max=1.0),
    Param('command_drop_rate', 0.0, 'Injected: probability a received command is thrown '
          'away', '', '', min=0.0, max=1.0),
    Param('fault_seed', 0, 'Seed of the injected faults', '', '', min=0, max=2**31 - 1,
          read_only=True),
]

FAULTS = ('drop_rate', 'duplicate_rate', 'reorder_rate', 'command_drop_rate')

# What the node declares: the plant model's parameters (set live), then its own.
SPECS = MODEL_SPECS + RUN_SPECS


def faults_from(values):
    """Build the injected faults (bridge.target_config.FaultInjection) from the values."""
    return FaultInjection(*(values[k] for k in FAULTS), seed=values['fault_seed'])
