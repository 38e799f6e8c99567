"""target_emulator's plain command line: the UDP target emulator (bridge/target.py), no ROS.

    target_emulator --key-file bridge.key --port 15230 --rate 1000
    python -m piezo_flapper_ros.cli.target_emulator --key-file bridge.key --port 15230

The target_emulator executable (nodes/target_emulator.py) runs this when given arguments
and no --ros-args. Exit status: 0 stopped by SIGINT/SIGTERM or --duration, 2 bad input.
"""

import argparse
import json
import signal
import sys

from ..bridge.keys import load_key
from ..bridge.realtime import set_realtime_priority
from ..bridge.target import TargetEmulator
from ..bridge.target_config import FaultInjection, MAX_COMMAND_WINDOW, TargetConfig
from ..core import thesis
from ..core.plant import PlantParams


def build_parser():
    p = argparse.ArgumentParser(
        prog='target_emulator',
        description='Emulated real-time target (plant model) speaking the bridge protocol '
                    'over UDP (docs/protocol.md).')
    p.add_argument('--key-file', default='',
                   help='file holding the key shared with the bridge (required; mode 0600, '
                        'at least 32 bytes; docs/protocol.md, "Key handling")')
    p.add_argument('--host', default='127.0.0.1', help='address to bind (default 127.0.0.1)')
    p.add_argument('--port', type=int, default=15230, help='UDP port (0: any free port)')
    p.add_argument('--rate', type=float, default=1000.0, help='loop rate in Hz (default 1000)')
    p.add_argument('--safe-voltage', type=float, default=0.0,
                   help='piezo volts applied when the host goes silent')
    p.add_argument('--host-timeout', type=float, default=0.2,
                   help='seconds without a host packet before going safe')
    p.add_argument('--v-min', type=float, default=thesis.AMP_OUTPUT_MIN_V,
                   help='lowest piezo volts a command may ask for (default -20: Section 3.6)')
    p.add_argument('--v-max', type=float, default=thesis.AMP_OUTPUT_MAX_V,
                   help='highest piezo volts a command may ask for (default 150: Section 3.6)')
    p.add_argument('--slew-limit', type=float, default=1.0e5,
                   help="the target's own slew limit, piezo V/s (default 1e5, the bridge's)")
    p.add_argument('--command-window', type=int, default=MAX_COMMAND_WINDOW,
                   help='apply the newest command answering one of the last N samples '
                        f'(default {MAX_COMMAND_WINDOW}: the newest received, as '
                        'plant_simulator; 1: only one answering the previous sample, later '
                        'ones dropped)')
    p.add_argument('--seed', type=int, default=0, help='sensor-noise seed of the plant')
    p.add_argument('--internal-rate', type=float, default=PlantParams().internal_rate_hz,
                   help="the plant model's internal integration rate in Hz (default 100 kHz; "
                        "plant_simulator's internal_rate_hz)")
    p.add_argument('--drop', type=float, default=0.0, help='probability a sample is dropped')
    p.add_argument('--duplicate', type=float, default=0.0,
                   help='probability a sample is sent twice')
    p.add_argument('--reorder', type=float, default=0.0,
                   help='probability a sample is sent after the next one')
    p.add_argument('--command-drop', type=float, default=0.0,
                   help='probability a received command is thrown away')
    p.add_argument('--fault-seed', type=int, default=0, help='seed of the injected faults')
    p.add_argument('--rt-priority', type=int, default=0,
                   help='run under SCHED_FIFO at this priority (1-99; needs root or '
                        'CAP_SYS_NICE; 0: normal scheduling)')
    p.add_argument('--duration', type=float, default=0.0, help='stop after this many seconds')
    p.add_argument('--stats', default='', help='write the counters (JSON) here at exit')
    p.add_argument('--record-ticks', action='store_true',
                   help='include per-tick (seq, t_ns, on_time, applied_answers, ao) and '
                        'every command latency in --stats')
    return p


def config_from_args(args):
    from dataclasses import replace
    faults = FaultInjection(args.drop, args.duplicate, args.reorder, args.command_drop,
                            args.fault_seed)
    cfg = TargetConfig(host=args.host, port=args.port, rate_hz=args.rate,
                       safe_voltage=args.safe_voltage, host_timeout_s=args.host_timeout,
                       command_window=args.command_window, faults=faults,
                       record_ticks=args.record_ticks, key=load_key(args.key_file),
                       v_min=args.v_min, v_max=args.v_max, slew_v_per_s=args.slew_limit)
    return cfg, replace(PlantParams(), seed=args.seed, internal_rate_hz=args.internal_rate)


def write_stats(path, emulator, counts):
    out = {'counts': counts, 'port': emulator.port, 'rate_hz': emulator.config.rate_hz}
    if emulator.config.record_ticks:
        out['ticks'] = emulator.ticks
        out['command_latencies_ns'] = emulator.command_latencies
    with open(path, 'w') as f:
        json.dump(out, f)


def main(argv=None):
    """Run the emulator outside ROS; prints one 'listening' line, exits on SIGINT/SIGTERM."""
    args = build_parser().parse_args(argv)
    try:
        cfg, plant_params = config_from_args(args)
        emu = TargetEmulator(cfg, plant_params)
    except (ValueError, OSError) as e:
        print(f'target_emulator: {e}', file=sys.stderr)
        return 2
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: emu.stop())
    refused = set_realtime_priority(args.rt_priority)
    if refused:
        print(f'target_emulator: {refused}; running with normal scheduling',
              file=sys.stderr)
    print(f'target_emulator listening on {cfg.host}:{emu.port} at {cfg.rate_hz:g} Hz',
          flush=True)
    try:
        counts = emu.run(args.duration or None)
    finally:
        emu.close()
    if args.stats:
        write_stats(args.stats, emu, counts)
    return 0


if __name__ == '__main__':
    sys.exit(main())
