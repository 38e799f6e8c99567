#!/usr/bin/env python3
"""Run CI's test command from fresh clones N times; print a line per run and a total.

    scripts/soak.py 5 --busy            # 5 clean-clone runs of .ci/run, one core kept busy
    scripts/soak.py 3 --ref HEAD~1      # another commit

Each run clones the repository's committed state (--ref, default HEAD) into a new
temporary folder, runs `bash .ci/run` there with CI=true as CI does (its own venv from
the project's files; pip's cache is shared), and reports its wall time, pytest's closing
counts, the slowest test and how many Fast DDS files /dev/shm gained. --busy runs a
process spinning on one core for the whole run. Exit status 0 only if every run passed.
"""

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_COUNTS = re.compile(r'(\d+) (passed|failed|skipped|errors?|deselected)')
_SLOWEST = re.compile(r'^\s*([\d.]+)s (?:call|setup|teardown)\s+(\S+)', re.M)


def fast_dds_files():
    try:
        return sum(1 for n in os.listdir('/dev/shm') if 'fastdds' in n)
    except OSError:
        return 0


def summary(log):
    """Return ({'passed': n, ...} from pytest's closing line, the slowest test)."""
    lines = [ln for ln in log.splitlines() if ' in ' in ln and _COUNTS.search(ln)]
    counts = {}
    if lines:
        for n, what in _COUNTS.findall(lines[-1]):
            counts['errors' if what.startswith('error') else what] = int(n)
    slow = _SLOWEST.search(log)
    return counts, (f'{float(slow.group(1)):.0f} s {slow.group(2)}' if slow else '')


def run_once(ref, workdir, busy, keep):
    folder = tempfile.mkdtemp(prefix='pfr-soak-', dir=workdir)
    clone = os.path.join(folder, 'repo')
    subprocess.run(['git', 'clone', '-q', ROOT, clone], check=True)
    subprocess.run(['git', '-C', clone, 'checkout', '-q', ref], check=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith(('ROS_', 'PFR_'))}
    env['CI'] = 'true'
    burner = None
    if busy:
        burner = subprocess.Popen([sys.executable, '-c', 'while True: pass'])
    shm = fast_dds_files()
    t0 = time.monotonic()
    try:
        proc = subprocess.run(['bash', '.ci/run'], cwd=clone, env=env, stdin=subprocess.DEVNULL,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    finally:
        if burner is not None:
            burner.kill()
            burner.wait()
    wall = time.monotonic() - t0
    log_path = os.path.join(folder, 'ci.log')
    with open(log_path, 'w') as f:
        f.write(proc.stdout)
    counts, slow = summary(proc.stdout)
    result = {'rc': proc.returncode, 'wall_s': wall, 'counts': counts, 'slowest': slow,
              'shm_gained': fast_dds_files() - shm, 'log': log_path}
    if not keep and proc.returncode == 0:
        shutil.rmtree(clone, ignore_errors=True)
    return result


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('runs', type=int, help='how many fresh-clone runs')
    ap.add_argument('--busy', action='store_true', help='keep one core busy meanwhile')
    ap.add_argument('--ref', default='HEAD', help='commit to test (default HEAD)')
    ap.add_argument('--workdir', default=None, help='where the clones go (default: /tmp)')
    ap.add_argument('--keep', action='store_true', help='keep passing clones too')
    args = ap.parse_args(argv)
    # A soak stopped by SIGTERM must not leave its busy process spinning (one did, and
    # the next soak ran with both cores busy): exit through run_once's finally.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if args.runs < 1:
        ap.error('runs must be at least 1')
    ref = subprocess.run(['git', '-C', ROOT, 'rev-parse', '--short', args.ref],
                         capture_output=True, text=True)
    if ref.returncode != 0:
        print(f'soak: {args.ref!r} is not a commit of {ROOT}', file=sys.stderr)
        return 2
    ref = ref.stdout.strip()
    green = 0
    walls = []
    for i in range(1, args.runs + 1):
        r = run_once(ref, args.workdir, args.busy, args.keep)
        ok = r['rc'] == 0 and r['counts'].get('failed', 0) == 0 and r['counts'].get('passed')
        green += bool(ok)
        walls.append(r['wall_s'])
        c = r['counts']
        print(f'run {i}/{args.runs} {ref}{" busy" if args.busy else ""}: '
              f'{"green" if ok else "RED"} rc {r["rc"]}, {c.get("passed", 0)} passed, '
              f'{c.get("failed", 0)} failed, {c.get("skipped", 0)} skipped, '
              f'{c.get("errors", 0)} errors, {r["wall_s"]:.0f} s; slowest {r["slowest"]}; '
              f'/dev/shm Fast DDS files {r["shm_gained"]:+d}; log {r["log"]}', flush=True)
    print(f'total: {green}/{args.runs} green, wall {min(walls):.0f}-{max(walls):.0f} s '
          f'(mean {sum(walls) / len(walls):.0f} s){", one core busy" if args.busy else ""}')
    return 0 if green == args.runs else 1


if __name__ == '__main__':
    sys.exit(main())
