"""Check the --params-file files of a node against its declared parameters before it runs.

rclpy applies a parameter file's values only to parameters a node declares and drops the
rest without a word, so a misspelt key (`kpp`) or a section that never matches leaves a
default in force. This module reads the files the way rcl does and refuses, in one line:
a file that does not exist or does not parse, and, in every section that applies to the
node, a key the node does not declare, a value of the wrong type, outside the declared
range or not one of the declared choices. Sections for other nodes are left alone, so
one file can hold the sections of a whole graph.

Which sections apply (rcl's matching, checked against rclpy 9.1.2 in
test/test_params_file.py): a section's name is its keys down to `ros__parameters`
joined by '/', a leading '/' added when missing; it is matched to the node's fully
qualified name segment by segment, '*' standing for one segment and '**' for any
number, none included (`/**`, `/**/pi_controller`, `/*`, `act1/*`). A wildcard inside a
segment (`/pi_*`) is a parse error for rcl. Scalars are typed as rcl types them (not as
YAML 1.1 does): quoted or `!!str` is a string; else y/yes/true/on (any of three
spellings) is a bool, then C strtol (base 0: 010 is 8), then strtod (1e3 and nan are
doubles), else a string.
"""

import difflib
import math
import re

import yaml

from .params import check_value, kind, Param

# rcl_yaml_param_parser's spellings (parse.c); any other case is a string.
_TRUE = {'y', 'Y', 'yes', 'Yes', 'YES', 'true', 'True', 'TRUE', 'on', 'On', 'ON'}
_FALSE = {'n', 'N', 'no', 'No', 'NO', 'false', 'False', 'FALSE', 'off', 'Off', 'OFF'}
_STR_TAG = 'tag:yaml.org,2002:str'
_PLAIN_TAG = 'tag:piezo_flapper_ros,plain'
_INT_RE = re.compile(r'[+-]?(0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)')
_FLOAT_RE = re.compile(r'[+-]?((\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|inf(inity)?|nan)',
                       re.IGNORECASE)
_NAME_RE = re.compile(r'[A-Za-z0-9_]+')
_YAML_SPECIAL = {'.nan': math.nan, '.NaN': math.nan, '.NAN': math.nan,
                 '.inf': math.inf, '.Inf': math.inf, '.INF': math.inf,
                 '-.inf': -math.inf, '-.Inf': -math.inf, '-.INF': -math.inf,
                 '+.inf': math.inf, '+.Inf': math.inf, '+.INF': math.inf}
_INT64 = 2**63
# Declared by rclpy's Node itself on every node, before any ParameterSet.
BUILTIN_PARAMETERS = {'use_sim_time': False, 'start_type_description_service': True}


class ParamsFileError(ValueError):
    """A parameter file the node refuses; str() is the one line printed on stderr."""


class _Loader(yaml.SafeLoader):
    # Untagged plain scalars keep a tag of their own, so rcl's typing can be applied
    # to their text; quoted and !!str ones resolve to str as usual.
    def resolve(self, kind, value, implicit):
        if kind is yaml.ScalarNode and implicit[0]:
            return _PLAIN_TAG
        return super().resolve(kind, value, implicit)


def rcl_scalar(node):
    """Type one YAML scalar node as rcl_yaml_param_parser does: bool, int, float or str."""
    text = node.value
    if node.tag != _PLAIN_TAG:
        return text if node.tag == _STR_TAG or node.style else _untagged(text)
    return _untagged(text)


def _untagged(text):
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    if _INT_RE.fullmatch(text):
        sign = -1 if text.startswith('-') else 1
        digits = text.lstrip('+-')
        base = 16 if digits[:2] in ('0x', '0X') else 8 if len(digits) > 1 and \
            digits[0] == '0' else 10
        value = sign * int(digits, base)
        if -_INT64 <= value < _INT64:
            return value
        return float(value)     # strtol overflows: strtod takes it
    if text in _YAML_SPECIAL:
        return _YAML_SPECIAL[text]
    if _FLOAT_RE.fullmatch(text):
        return float(text)
    return text


class Entry:
    """One parameter value of a file: where it is, which section, its name and value."""

    __slots__ = ('path', 'line', 'section', 'name', 'value')

    def __init__(self, path, line, section, name, value):
        self.path, self.line, self.section = path, line, section
        self.name, self.value = name, value

    def where(self):
        return f'parameter file {self.path} line {self.line}: [{self.section}] {self.name}'


def _fail(path, node, problem):
    line = f' line {node.start_mark.line + 1}' if node is not None else ''
    raise ParamsFileError(f'parameter file {path}{line}: {problem}')


def load(path):
    """Read one parameter file: return {section name: [Entry]}, raise ParamsFileError.

    Refuses what rcl refuses (a missing or unreadable file, bad YAML, a value before
    `ros__parameters`, a key without a value, a list of mixed types, a wildcard inside
    a name segment) and a file whose top level is not a mapping of node names.
    """
    from ..inputs import InputError, read_text
    try:
        # Refuses a FIFO or device before opening it (it would block or never end).
        text = read_text(path, 'parameter file')
    except InputError as e:
        raise ParamsFileError(str(e)) from None
    try:
        root = yaml.compose(text, Loader=_Loader)
    except yaml.YAMLError as e:
        mark = getattr(e, 'problem_mark', None)
        at = f' line {mark.line + 1} column {mark.column + 1}' if mark else ''
        problem = getattr(e, 'problem', None) or str(e).splitlines()[0]
        raise ParamsFileError(f'parameter file {path}{at}: YAML does not parse: '
                              f'{problem}') from None
    sections = {}
    if root is None:
        # rcl takes an empty file as no parameters; given on purpose, it is a mistake.
        raise ParamsFileError(f'parameter file {path}: empty (no node sections)')
    if not isinstance(root, yaml.MappingNode):
        _fail(path, root, 'expected a mapping of node names to `ros__parameters`')
    _walk_names(path, root, [], sections)
    return sections


def _key(path, key_node):
    if not isinstance(key_node, yaml.ScalarNode):
        _fail(path, key_node, 'expected a name as a key')
    return key_node.value


def _walk_names(path, mapping, names, sections):
    for key_node, value in mapping.value:
        key = _key(path, key_node)
        if key == 'ros__parameters':
            section = section_name(names)
            if not names:
                _fail(path, key_node, '`ros__parameters` needs a node name above it')
            for seg in section.split('/')[1:]:
                if '*' in seg and seg not in ('*', '**'):
                    _fail(path, key_node, f"section '{section}': a wildcard must be a whole "
                          "name segment ('*' or '**')")
                if seg not in ('*', '**') and not _NAME_RE.fullmatch(seg):
                    _fail(path, key_node, f"section '{section}': expected a node name or "
                          "namespace of letters, digits and '_' between the '/'")
            if not isinstance(value, yaml.MappingNode):
                _fail(path, value, f"section '{section}': expected a mapping of parameter "
                      'names to values under `ros__parameters`')
            entries = sections.setdefault(section, [])
            _walk_params(path, section, value, [], entries)
        elif isinstance(value, yaml.MappingNode):
            _walk_names(path, value, names + [key], sections)
        else:
            _fail(path, value, f"'{key}': expected a node name or namespace mapping "
                  'that ends in `ros__parameters` (rcl: a value before ros__parameters)')


def _walk_params(path, section, mapping, prefix, entries):
    for key_node, value in mapping.value:
        name = '.'.join(prefix + [_key(path, key_node)])
        if isinstance(value, yaml.MappingNode):
            _walk_params(path, section, value, prefix + [name.rsplit('.', 1)[-1]], entries)
            continue
        line = key_node.start_mark.line + 1
        if isinstance(value, yaml.ScalarNode):
            if value.tag == _PLAIN_TAG and value.value == '':
                _fail(path, key_node, f'[{section}] {name}: expected a value, got none')
            entries.append(Entry(path, line, section, name, rcl_scalar(value)))
            continue
        items = []
        for item in value.value:
            if not isinstance(item, yaml.ScalarNode):
                _fail(path, item, f'[{section}] {name}: expected a list of plain values')
            items.append(rcl_scalar(item))
        kinds = {kind(v) for v in items}
        if len(kinds) > 1:
            _fail(path, value, f'[{section}] {name}: expected a list of one type, got '
                  + ', '.join(sorted(kinds)))
        entries.append(Entry(path, line, section, name, items))


def section_name(names):
    """Return the node name rcl makes of nested keys: joined by '/', absolute."""
    joined = '/'.join(n.strip('/') for n in names if n.strip('/'))
    return '/' + joined


def applies(section, fq_name):
    """Return True when a section (`/**`, `/act1/*`, `/pi_controller`) matches fq_name."""
    pattern = [s for s in section.split('/') if s]
    name = [s for s in fq_name.split('/') if s]

    def match(p, n):
        if not p:
            return not n
        if p[0] == '**':
            return any(match(p[1:], n[i:]) for i in range(len(n) + 1))
        return bool(n) and (p[0] == '*' or p[0] == n[0]) and match(p[1:], n[1:])

    return match(pattern, name)


def ros_args_files(argv):
    """Return the --params-file paths of the --ros-args sections of argv, in order."""
    files = []
    in_ros = False
    it = iter(argv or ())
    for arg in it:
        if arg == '--ros-args':
            in_ros = True
        elif arg == '--' and in_ros:
            in_ros = False
        elif in_ros and arg == '--params-file':
            path = next(it, None)
            if path is not None:
                files.append(path)
    return files


def _unknown(entry, fq_name, known):
    close = difflib.get_close_matches(entry.name, sorted(known), n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ''
    return (f'{entry.where()}: not a parameter of {fq_name}; expected one it '
            f'declares{hint}')


class Check:
    """The parameter files of one node process, loaded and then checked at construction.

    Check(argv) loads every --params-file (raising ParamsFileError); each ParameterSet
    given it (ros/parameters.ParameterSet's `check`, the CheckedContext of
    ros/node_runner.run_node) calls check_specs
    before it declares its specs (rclpy would raise on a wrong type or range with no word
    of the file), and check.finish(node) then refuses keys the node never declared.
    """

    def __init__(self, argv):
        self.files = [(path, load(path)) for path in ros_args_files(argv)]
        self.specs = {}

    def entries(self, fq_name):
        """Every Entry of every section that applies to fq_name, in file order."""
        return [e for _, sections in self.files for section, entries in sections.items()
                if applies(section, fq_name) for e in entries]

    def check_specs(self, fq_name, specs):
        """Raise ParamsFileError for the first bad value of these specs (+ how many more)."""
        by_name = {s.name: s for s in specs}
        self.specs.update(by_name)
        problems = [f'{e.where()}: {p}' for e in self.entries(fq_name) if e.name in by_name
                    for p in [check_value(by_name[e.name], e.value)] if p]
        _raise_first(fq_name, problems)

    def finish(self, node):
        """Raise ParamsFileError for a key of an applying section that node never declared."""
        fq_name = node.get_fully_qualified_name()
        # Depth 0 is ListParameters' DEPTH_RECURSIVE: every declared name, nested ones too.
        declared = node.list_parameters([], 0).names
        known = set(self.specs) | set(BUILTIN_PARAMETERS) | set(declared)
        problems = [_unknown(e, fq_name, known) for e in self.entries(fq_name)
                    if e.name not in known]
        # rclpy's own parameters, as Params of their defaults' types.
        builtin = [f'{e.where()}: {p}' for e in self.entries(fq_name)
                   if e.name in BUILTIN_PARAMETERS and e.name not in self.specs
                   for p in [check_value(Param(e.name, BUILTIN_PARAMETERS[e.name], ''),
                                         e.value)] if p]
        _raise_first(fq_name, problems + builtin)


def _raise_first(fq_name, problems):
    if problems:
        more = f' (+{len(problems) - 1} more)' if len(problems) > 1 else ''
        raise ParamsFileError(f'{fq_name}: {problems[0]}{more}')


# ------------------------------------------------------------ reading and writing

def node_values(path):
    """Return {node name: {parameter: value}} of a parameter file, typed as rcl types them.

    Section names lose their namespace ('/act1/plant_simulator', '/**/plant_simulator':
    'plant_simulator'); raises ParamsFileError for a file rcl would refuse.
    """
    out = {}
    for section, entries in load(path).items():
        out.setdefault(section.rsplit('/', 1)[-1], {}).update(
            (e.name, e.value) for e in entries)
    return out


def write(path, data, comment=''):
    """Write a node-keyed ROS 2 parameter file, with `comment` lines on top."""
    from pathlib import Path
    text = ''.join(f'# {line}\n' if line else '#\n' for line in comment.splitlines())
    text += yaml.safe_dump(data, sort_keys=False, default_flow_style=False)
    Path(path).write_text(text)


def node_key(node, namespace=''):
    """Return the file key of a node: '/<namespace>/<node>' ('/**' for any namespace).

    rcl matches '/**/<node>' for --params-file in any namespace, but `ros2 param load`
    (rclpy's parameter_dict_from_yaml_file) matches only the node's own full name or a
    bare '/**': the default, the node's own name, serves both.
    """
    ns = namespace.strip().rstrip('/')
    if ns and not ns.startswith('/'):
        ns = '/' + ns
    return f'{ns}/{node}'
