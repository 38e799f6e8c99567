"""The house plan's rules that a reader cannot see at a glance (issue 19).

No import circle in the package, lazy imports inside functions included (the one there
was, nodes/common.py <-> nodes/params_file.py, went through two of them); the layers
meant to run without ROS (core/, bridge/, schema/) import no rclpy; at most three loose
modules at the package's top level; argparse only in cli/; no module over 600 lines in
the package or test/; and each module of nodes/ one Node class and main().
"""

import ast
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PKG = 'piezo_flapper_ros'


def _modules():
    mods = {}
    for folder, _, files in os.walk(os.path.join(ROOT, PKG)):
        for f in files:
            if f.endswith('.py'):
                path = os.path.join(folder, f)
                name = os.path.relpath(path, ROOT)[:-3].replace(os.sep, '.')
                mods[name.removesuffix('.__init__')] = path
    return mods


def import_graph():
    """Return {module: set of package modules it imports anywhere in its text}."""
    mods = _modules()
    edges = {}
    for name, path in mods.items():
        base = name.split('.') if path.endswith('__init__.py') else name.split('.')[:-1]
        with open(path) as f:
            tree = ast.parse(f.read())
        found = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                up = base[:len(base) - node.level + 1] if node.level else []
                mod = '.'.join(up + ([node.module] if node.module else []))
                targets = [mod] + [f'{mod}.{a.name}' for a in node.names]
            else:
                continue
            for t in targets:
                while t and t not in mods:
                    t = t.rpartition('.')[0]
                if t and t != name:
                    found.add(t)
        edges[name] = found
    return edges


def circles(edges):
    """Return the strongly connected sets of more than one module (Tarjan)."""
    index, low, stack, out = {}, {}, [], []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while not group or group[-1] != v:
                group.append(stack.pop())
            if len(group) > 1:
                out.append(sorted(group))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_checker_finds_a_circle():
    # The check must be able to fail: a two-module circle and a three-module one.
    assert circles({'a': {'b'}, 'b': {'a'}, 'c': {'a'}}) == [['a', 'b']]
    assert circles({'a': {'b'}, 'b': {'c'}, 'c': {'a'}}) == [['a', 'b', 'c']]
    edges = import_graph()
    assert f'{PKG}.schema.params_file' in edges[f'{PKG}.ros.node_runner']   # seen when lazy


def test_no_import_circle():
    assert circles(import_graph()) == []


def test_rclpy_free_layers_import_without_rclpy():
    # In a fresh interpreter: every module of core/, bridge/ and schema/ (the parameter
    # specs and the parameter-file checker the tools use without a ROS context), and
    # inputs. Nothing else may have loaded rclpy first.
    names = sorted(n for n in import_graph()
                   if n.startswith((f'{PKG}.core', f'{PKG}.bridge', f'{PKG}.schema'))) + \
        [f'{PKG}.inputs']
    code = ('import importlib, sys\n'
            f'for n in {names!r}:\n'
            '    importlib.import_module(n)\n'
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'rclpy'))\n")
    r = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == '[]', r.stdout
    assert f'{PKG}.bridge.safety' in names and f'{PKG}.core.hysteresis' in names
    assert f'{PKG}.schema.params_file' in names and f'{PKG}.schema.plant_simulator' in names


def loose_modules():
    """Return the package's top-level modules other than __init__.py."""
    return sorted(f for f in os.listdir(os.path.join(ROOT, PKG))
                  if f.endswith('.py') and f != '__init__.py')


def test_at_most_three_loose_modules_at_the_top_level():
    # Issue 19: the rest lives in folders that say what they are (runner/, cli/, ...).
    loose = loose_modules()
    assert len(loose) <= 3, loose
    assert 'inputs.py' in loose    # the check must see real files


def test_only_cli_imports_argparse():
    # The tools' command lines are cli/'s job; the library under them takes arguments.
    uses_argparse = {}
    for name, path in _modules().items():
        with open(path) as f:
            tree = ast.parse(f.read())
        uses_argparse[name] = any(
            (isinstance(n, ast.Import) and any(a.name == 'argparse' for a in n.names))
            or (isinstance(n, ast.ImportFrom) and n.module == 'argparse')
            for n in ast.walk(tree))
    users = sorted(n for n, uses in uses_argparse.items() if uses)
    assert users and all(n.startswith(f'{PKG}.cli.') for n in users), users
    assert f'{PKG}.cli.campaign' in users


def test_one_executable_table_for_setup_and_the_graph():
    # setup.py's console scripts, the graph's node classes and the scenarios' node specs
    # all come from executables.py; every entry must name a module with a main().
    import importlib
    from piezo_flapper_ros import executables
    from piezo_flapper_ros.runner import graph, scenario
    assert graph.NODES == tuple(executables.GRAPH_NODES)
    assert set(scenario._node_specs()) == set(executables.GRAPH_NODES)
    for name, module in executables.EXECUTABLES.items():
        assert callable(importlib.import_module(module).main), name
    for name in executables.GRAPH_NODES:
        assert executables.node_class(name).__module__ == executables.EXECUTABLES[name]
    with open(os.path.join(ROOT, 'setup.py')) as f:
        assert "_table['console_scripts']()" in f.read()


def test_ros_arguments_are_stripped_as_rcl_reads_them():
    # Each --ros-args section ends at '--' or the end; a '--' outside one is the tool's.
    from piezo_flapper_ros.executables import strip_ros_args
    argv = ['a', '--ros-args', '-r', 'x:=y', '--', 'b', '--ros-args', '-p', 'k:=1', '--', 'c']
    assert strip_ros_args(argv) == ['a', 'b', 'c']
    assert strip_ros_args(['a', '--', 'b']) == ['a', '--', 'b']
    assert strip_ros_args(['a', '--ros-args', '--log-level', 'debug']) == ['a']


MAX_LINES = 600


def test_no_module_over_600_lines():
    # Issue 19: a module that grows past this has more than one job; split it.
    long = {}
    for top in (PKG, 'test'):
        for folder, _, files in os.walk(os.path.join(ROOT, top)):
            for f in files:
                if f.endswith('.py'):
                    path = os.path.join(folder, f)
                    with open(path) as fh:
                        n = sum(1 for _ in fh)
                    if n > MAX_LINES:
                        long[os.path.relpath(path, ROOT)] = n
    assert long == {}, long


def _node_module_shape(path):
    """Return (names of the classes deriving from Node, other classes, top-level defs)."""
    with open(path) as f:
        tree = ast.parse(f.read())
    nodes, others = [], []
    for n in ast.walk(tree):
        if isinstance(n, ast.ClassDef):
            bases = {b.id if isinstance(b, ast.Name) else getattr(b, 'attr', '')
                     for b in n.bases}
            (nodes if 'Node' in bases else others).append(n.name)
    defs = {n.name: n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    return nodes, others, defs


def test_each_node_module_holds_one_node_class_and_main():
    # nodes/ is only nodes: one Node class and main() per executable, nothing else at its
    # top level but constants; a module that must not import rclpy before main() decides
    # (target_emulator's plain mode) may build its class in one factory function.
    folder = os.path.join(ROOT, PKG, 'nodes')
    seen = []
    for f in sorted(os.listdir(folder)):
        if not f.endswith('.py') or f == '__init__.py':
            continue
        nodes, others, defs = _node_module_shape(os.path.join(folder, f))
        assert len(nodes) == 1 and not others, (f, nodes, others)
        assert 'main' in defs and isinstance(defs['main'], ast.FunctionDef), f
        rest = [name for name in defs if name not in ('main', nodes[0])]
        for name in rest:
            inner = [c.name for c in ast.walk(defs[name]) if isinstance(c, ast.ClassDef)]
            assert inner == nodes, (f, name)
        assert len(rest) <= 1, (f, rest)
        seen.append(f)
    assert 'plant_simulator.py' in seen and 'target_emulator.py' in seen
