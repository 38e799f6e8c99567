"""One parameter's definition (Param) and the one check of a value against it.

A Param holds what a node declares (default, description, unit, source, range, choices,
read_only); ros/parameters.py makes its ParameterDescriptor. check_value is how every
value is judged: a parameter file's (rcl's types: a double is not an integer), a
scenario's and a live set's.
"""

from dataclasses import dataclass
import math

REL_TOL = 1e-6      # rclpy Node.PARAM_REL_TOL: range edges are inclusive within it


@dataclass(frozen=True)
class Param:
    """One declared parameter: default, unit, source and the limits a set must respect."""

    name: str
    default: object
    description: str
    unit: str = ''
    source: str = ''
    min: float = None
    max: float = None
    read_only: bool = False
    choices: tuple = ()


def kind(value):
    """Return rcl's name of a value's type: bool, integer, double, string, '<kind> list'."""
    if isinstance(value, bool):
        return 'bool'
    if isinstance(value, int):
        return 'integer'
    if isinstance(value, float):
        return 'double'
    if isinstance(value, str):
        return 'string'
    if isinstance(value, list):
        inner = {kind(v) for v in value}
        return (inner.pop() if len(inner) == 1 else 'empty') + ' list'
    return type(value).__name__


def _a(kind):
    return ('an ' if kind[0] in 'aeiou' else 'a ') + kind


def _num(x):
    return f'{x:g}' if isinstance(x, float) else str(x)


def check_value(spec, value, int_for_double=False):
    """Return what is wrong with `value` for the Param `spec` ('' when nothing is).

    The one check of a value, for parameter files (rcl's types), scenario files
    (int_for_double: a scenario's 10 is a number for a double) and parameter sets.
    """
    want = kind(spec.default)
    got = kind(value)
    if int_for_double and want == 'double' and got == 'integer':
        got = 'double'
    if got != want:
        hint = ' (write 1.0, not 1)' if want == 'double' and got == 'integer' else ''
        return f'expected {_a(want)}{hint}, got {got} {value!r}'
    if isinstance(value, float) and not math.isfinite(value):
        return f'expected a finite double, got {value!r}'
    if spec.choices and value not in spec.choices:
        return f'expected one of {", ".join(map(str, spec.choices))}, got {value!r}'
    if want in ('integer', 'double') and (spec.min is not None or spec.max is not None):
        lo = spec.min if spec.min is not None else -math.inf
        hi = spec.max if spec.max is not None else math.inf

        def close(edge):
            return math.isfinite(edge) and math.isclose(value, edge, rel_tol=REL_TOL)

        inside = lo <= value <= hi if want == 'integer' else (
            lo < value < hi or close(lo) or close(hi))
        if not inside:
            return f'expected {_a(want)} in [{_num(lo)}, {_num(hi)}], got {value!r}'
    return ''
