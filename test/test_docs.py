"""The commands README.md and docs/ show work as printed (issue 21).

`ros2 param set` types its value with yaml.safe_load (YAML 1.1): `4.0e9` is a string
there (a YAML 1.1 float needs the exponent's sign, `4.0e+9`), so ros2cli answers
"Wrong parameter type" and keeps the old value. rclpy.parameter.get_parameter_value is
the same guess ros2cli makes, so the test types every shown value with it.
"""

import glob
import os
import re

from rcl_interfaces.msg import ParameterType
from rclpy.parameter import get_parameter_value

from piezo_flapper_ros.runner.scenario import _node_specs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = [os.path.join(ROOT, 'README.md')] + sorted(glob.glob(os.path.join(ROOT, 'docs', '*.md')))
# Across a line break too: README wraps some commands inside a paragraph.
PARAM_SET = re.compile(r'ros2\s+param\s+set\s+(/[\w/]+)\s+(\w+)\s+([^\s`]+)')
UNSIGNED_EXPONENT = re.compile(r'\b\d+(\.\d*)?[eE]\d')
TYPE_OF = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
           float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


def _commands():
    out = []
    for path in DOCS:
        with open(path) as f:
            text = f.read()
        for m in PARAM_SET.finditer(text):
            line = text.count('\n', 0, m.start()) + 1
            out.append((f'{os.path.relpath(path, ROOT)}:{line}', *m.groups()))
    return out


def test_docs_show_param_set_commands():
    # README's live-tuning section shows at least these three (ki, mode, bouc_wen_d).
    assert len(_commands()) >= 3


def test_no_unsigned_exponent_in_param_set_lines():
    bad = [f'{where}: {value}' for where, _, _, value in _commands()
           if UNSIGNED_EXPONENT.search(value)]
    assert not bad, f'ros2cli reads these as strings (write e.g. 4.0e+9): {bad}'


def test_param_set_values_have_the_declared_type():
    specs = _node_specs()
    problems = []
    for where, node, name, value in _commands():
        node = node.rstrip('/').split('/')[-1]
        by_name = {s.name: s for s in specs[node]}
        assert name in by_name, f'{where}: {node} declares no parameter {name}'
        want = TYPE_OF[type(by_name[name].default)]
        got = get_parameter_value(value).type
        if got != want:
            problems.append(f'{where}: {name} {value} is typed {got}, declared {want}')
    assert not problems, problems


def _row_names(row):
    """Parameter names a README table row gives: `a`, `a/b/c` (a_A/B: a_A, a_B), `a_*`."""
    names, prefixes = set(), []
    for item in re.findall(r'`([^`]+)`', row):
        first, *more = item.split('/')
        names.add(first)
        stem = re.match(r'(.*_)[A-Za-z0-9]+$', first)
        for m in more:
            names.add(m)
            if stem:
                names.add(stem.group(1) + m)
        if first.endswith('*'):
            prefixes.append(first[:-1])
    return names, prefixes


def test_readme_parameter_table_names_every_declared_parameter():
    # Issue 21: lookahead_steps, clock_period_s and diagnostics_period_s were missing.
    with open(DOCS[0]) as f:
        rows = dict(re.findall(r'^\| (\w+) \| (.*) \|$', f.read(), re.M))
    missing = []
    for node, specs in _node_specs().items():
        names, prefixes = _row_names(rows[node])
        missing += [f'{node}.{s.name}' for s in specs if s.name not in names
                    and not any(s.name.startswith(p) for p in prefixes)]
    assert not missing, missing
