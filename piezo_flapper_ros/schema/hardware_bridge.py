"""hardware_bridge's parameters: back-end, target link, safety gate and scaling."""

from ..bridge.safety import ESTOP_WINDOW_M
from ..bridge.scaling import Scaling
from ..core import thesis
from .params import Param

BACKENDS = ('udp', 'nidaqmx')
_S = Scaling()

SPECS = [
    Param('backend', 'udp', "I/O behind the bridge: 'udp' (real-time target, docs/protocol.md) "
          "or 'nidaqmx' (a DAQ on this host)", '', 'Section 3.6', choices=BACKENDS,
          read_only=True),
    Param('target_host', '127.0.0.1', 'Address of the real-time target', '', '',
          read_only=True),
    Param('key_file', '', 'Path of the file holding the key shared with the target (mode '
          '0600, at least 32 bytes; the key itself is never a parameter); udp backend',
          '', 'docs/protocol.md, Key handling', read_only=True),
    Param('target_port', 15230, 'UDP port of the real-time target', '', 'docs/protocol.md',
          min=1, max=65535, read_only=True),
    Param('local_port', 0, 'UDP port the bridge binds, on the interface that routes to '
          'target_host only (0: any free port)', '', '', min=0, max=65535, read_only=True),
    Param('control_rate_hz', 1000.0, "Sample rate of the target's loop (must match it)", 'Hz',
          'Section 1.4: laser at 1 kHz', min=10.0, max=1e5, read_only=True),
    Param('running', True, 'Ask the target to stream (false: target idles at safe_voltage)',
          '', ''),
    Param('min_subscribers', 1, 'Start only when this many subscribers see `measurement`',
          '', '', min=0, max=100),
    Param('duration_s', 0.0, 'Stop the stream after this much target time (0: never)', 's',
          '', min=0.0, max=1e6),
    Param('command_timeout_s', 0.05, 'No fresh drive for this long ramps the drive to '
          'safe_voltage and raises a fault', 's', 'Section 3.6 emergency stop', min=1e-4,
          max=10.0),
    Param('safe_voltage', 0.0, 'Piezo voltage driven to on a fault', 'V', '', min=-20.0,
          max=150.0),
    Param('v_min', thesis.AMP_OUTPUT_MIN_V, 'Lowest drive (piezo) voltage let through', 'V',
          'Section 3.6: -20 V, or tighter', min=thesis.AMP_OUTPUT_MIN_V,
          max=thesis.AMP_OUTPUT_MAX_V),
    Param('v_max', thesis.AMP_OUTPUT_MAX_V, 'Highest drive (piezo) voltage let through', 'V',
          'Section 3.6: +150 V, or tighter', min=thesis.AMP_OUTPUT_MIN_V,
          max=thesis.AMP_OUTPUT_MAX_V),
    Param('slew_limit_v_per_s', 1.0e5, 'Largest drive change per second let through', 'V/s',
          'Table 7: a 2 ms rise to 15 um needs ~45 V/2 ms = 2.3e4 V/s; amplifier 1.55e6 V/s',
          min=1.0, max=thesis.AMP_SLEW_V_PER_S),
    Param('estop_signal', 'laser', 'Displacement the emergency stop watches', '',
          'Section 3.6: the laser sees the flapper', choices=('laser', 'strain_gauge')),
    Param('estop_min_m', -ESTOP_WINDOW_M, 'Lowest flapper displacement allowed', 'm',
          'Table 5: +-15 um stroke, + Table 7: 10 % overshoot', min=-1e-3, max=1e-3),
    Param('estop_max_m', ESTOP_WINDOW_M, 'Highest flapper displacement allowed', 'm',
          'Table 5: +-15 um stroke, + Table 7: 10 % overshoot', min=-1e-3, max=1e-3),
    Param('estop_samples', 3, 'Consecutive samples outside the window that latch the stop '
          '(1: the first one)', '', 'a single noisy laser sample must not trip it', min=1,
          max=1000),
    Param('estop_reset', False, 'Set true to clear a latched emergency stop (reads back '
          'false once done)', '', ''),
    Param('target_timeout_s', 0.1, 'No packet from the target for this long raises a fault',
          's', '', min=1e-3, max=60.0),
    Param('heartbeat_period_s', 0.05, 'Period of the heartbeat to the target', 's', '',
          min=1e-3, max=10.0),
    Param('realtime_priority', 0, 'SCHED_FIFO priority of all bridge threads (0: normal '
          'scheduling; needs root or CAP_SYS_NICE)', '', 'docs/protocol.md', min=0, max=99,
          read_only=True),
    Param('diagnostics_period_s', 0.1, 'Period of the diagnostics message (wall time)', 's',
          '', min=1e-3, max=100.0),
    Param('amp_gain', _S.amp_gain, 'Piezo volts per AO volt (LA75C)', 'V/V',
          'Section 4.2: gain 20', min=1e-3, max=1e3, read_only=True),
    Param('laser_gain_v_per_m', _S.laser_gain_v_per_m, 'Laser AI volts per metre', 'V/m',
          'ILD2300-2: 10 V over 2 mm', min=1e-3, max=1e9, read_only=True),
    Param('laser_offset_v', _S.laser_offset_v, 'Laser AI volts at flapper zero', 'V',
          'mid-range mounting', min=-10.0, max=10.0, read_only=True),
    Param('strain_gauge_gain_v_per_m', _S.strain_gauge_gain_v_per_m,
          'Strain-gauge AI volts per metre at the flapper point', 'V/m',
          'SG75: 10 V over the 82 um free stroke (Table 6)', min=1e-3, max=1e9,
          read_only=True),
    Param('strain_gauge_offset_v', _S.strain_gauge_offset_v, 'Strain-gauge AI volts at zero',
          'V', '', min=-10.0, max=10.0, read_only=True),
    Param('monitor_gain', _S.monitor_gain, 'Amplifier monitor AI volts per piezo volt', 'V/V',
          'LA75C monitor: 1/20', min=1e-6, max=1e3, read_only=True),
    Param('daqmx_ao_channel', 'cDAQ1Mod1/ao0', 'nidaqmx backend: AO channel to the amplifier',
          '', 'NI 9264', read_only=True),
    Param('daqmx_ai_channels', 'cDAQ1Mod2/ai0:2', 'nidaqmx backend: AI channels laser, strain '
          'gauge, amplifier monitor', '', 'NI 9239', read_only=True),
]
