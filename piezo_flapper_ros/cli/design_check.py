"""design_check: the thesis's design figures for an APA + flapper, checked against Tables 5 and 6.

    ros2 run piezo_flapper_ros design_check [--params FILE.yaml] [--json]

FILE.yaml is a plain mapping of DesignParameters field names (SI units) or a ROS 2
parameter file, of which the plant_simulator node's matching keys are used. Exit codes:
0 all decided checks pass, 1 a check fails, 2 unusable arguments or parameters.
No ROS context is needed; ROS arguments appended by ros2 run are ignored.
"""

import argparse
import json
import re
import sys

import yaml

from ..core import design
from ..executables import strip_ros_args


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads 5.0e6 and 1e-3 as floats, as ROS 2 parameter files do.

    PyYAML follows YAML 1.1, where an exponent needs a dot and a sign, so 0.58e6 would
    arrive as a string.
    """


_Loader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r'^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+$'),
    list('-+.0123456789'))


def load_parameters(path):
    """Read a design from a YAML file; raises design.ParameterError with a one-line reason."""
    from ..inputs import InputError, load_yaml
    try:
        data = load_yaml(path, 'design file', loader=_Loader)
    except InputError as e:
        # main() puts the path in front: the reason alone here.
        reason = str(e)[len(f'design file {path}'):].lstrip(':').strip()
        raise design.ParameterError(None, reason) from None
    return design.DesignParameters.from_mapping(data)


def _quantity(value, unit):
    """Format one SI value in the unit a designer reads (um, mm, N/um, g)."""
    if value is None:
        return '-'
    if isinstance(value, list):
        if unit == 'm' and len(value) == 3:
            return ' x '.join(f'{1e3 * v:g}' for v in value) + ' mm'
        return '..'.join(_quantity(v, unit) for v in value)
    if unit == 'm':
        return f'{1e3 * value:.3f} mm' if abs(value) >= 1e-3 else f'{1e6 * value:.2f} um'
    if unit == 'm/V':
        return f'{1e6 * value:.4f} um/V'
    if unit == 'N/m':
        return f'{1e-6 * value:.3f} N/um'
    if unit == 'kg':
        return f'{1e3 * value:.2f} g'
    return f'{value:.4g} {unit}'.rstrip()


def _signed(value, unit):
    text = _quantity(abs(value), unit)
    return ('+' if value >= 0 else '-') + text


def format_report(report):
    """Return the report as text: figures, then each check with its margin."""
    lines = ['Design figures (SI values shown in um, mm, N/um, g)']
    for name, f in report['figures'].items():
        lines.append(f'  {name:38s} {_quantity(f["value"], f["unit"]):>16s}  ({f["source"]})')
    for title, key in (('Table 5 specification', 'spec_checks'),
                       ('Table 6 catalogue (APA60SM)', 'catalogue_checks')):
        lines.append(title)
        for c in report[key]:
            status = {'pass': 'PASS', 'fail': 'FAIL'}.get(c['status'], 'n/a ')
            text = f'  {status}  {c["name"]}: '
            if c['value'] is None:
                text += f'limit {c["relation"]} {_quantity(c["limit"], c["unit"])}, '
                text += c['status']
            else:
                text += (f'{_quantity(c["value"], c["unit"])} {c["relation"]} '
                         f'{_quantity(c["limit"], c["unit"])}, '
                         f'margin {_signed(c["margin"], c["unit"])}')
            lines.append(text + (f'  [{c["note"]}]' if c['note'] else ''))
    open_items = [c['name'] for c in report['spec_checks'] + report['catalogue_checks']
                  if c['passed'] is None]
    verdict = 'all checks pass' if report['passed'] else 'SOME CHECKS FAIL'
    if open_items:
        verdict += f' ({", ".join(open_items)}: {design.HYSTERESIS_STATUS})'
    lines.append('Result: ' + verdict)
    return '\n'.join(lines)


def build_parser():
    """Return the command-line parser (ROS arguments are stripped before it runs)."""
    parser = argparse.ArgumentParser(
        prog='design_check',
        description='Print the thesis design figures of an APA + flapper and check them '
                    'against Table 5 (specification) and Table 6 (APA60SM catalogue).')
    parser.add_argument('--params', metavar='YAML',
                        help='design parameters: a mapping of DesignParameters fields (SI), '
                             'or a ROS 2 parameter file (plant_simulator node)')
    parser.add_argument('--json', action='store_true', help='print the report as JSON')
    return parser


def main(argv=None):
    """Run design_check; return 0 (pass), 1 (a check fails) or 2 (bad arguments)."""
    argv = strip_ros_args(sys.argv[1:] if argv is None else list(argv))
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 2
    try:
        params = load_parameters(args.params) if args.params else design.DesignParameters()
    except design.ParameterError as e:
        print(f'design_check: {args.params}: {e}'.replace('\n', ' '), file=sys.stderr)
        return 2
    report = design.design_report(params)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_report(report))
    return 0 if report['passed'] else 1


if __name__ == '__main__':
    sys.exit(main())
