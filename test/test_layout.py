"""The house plan's rules that a reader cannot see at a glance (issue 19).

No import circle in the package, lazy imports inside functions included (the one there
was, nodes/common.py <-> nodes/params_file.py, went through two of them); and the layers
meant to run without ROS (core/, bridge/, the parameter-file checker) import no rclpy.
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
    assert f'{PKG}.nodes.params_file' in edges[f'{PKG}.nodes.common']   # seen when lazy


def test_no_import_circle():
    assert circles(import_graph()) == []


def test_rclpy_free_layers_import_without_rclpy():
    # In a fresh interpreter: every module of core/ and bridge/, and params_file, which
    # the tools use without a ROS context. Nothing else may have loaded rclpy first.
    names = sorted(n for n in import_graph()
                   if n.startswith((f'{PKG}.core', f'{PKG}.bridge'))) + \
        [f'{PKG}.nodes.params_file', f'{PKG}.inputs']
    code = ('import importlib, sys\n'
            f'for n in {names!r}:\n'
            '    importlib.import_module(n)\n'
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'rclpy'))\n")
    r = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == '[]', r.stdout
    assert f'{PKG}.bridge.safety' in names and f'{PKG}.core.hysteresis' in names
