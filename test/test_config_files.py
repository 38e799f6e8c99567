"""config/<node>.yaml is generated from the node specs and says what the code declares."""
import importlib.util
import os

import pytest

from piezo_flapper_ros.schema import params_file as pf

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _generator():
    spec = importlib.util.spec_from_file_location(
        'gen_config', os.path.join(ROOT, 'scripts', 'gen_config.py'))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


GEN = _generator()


@pytest.mark.parametrize('node', sorted(GEN.NODES))
def test_config_file_is_the_generators_output(node):
    # A hand edit, or a spec changed without `python3 scripts/gen_config.py`, drifts the
    # file a --params-file user starts from away from what the node declares.
    with open(os.path.join(ROOT, 'config', f'{node}.yaml'), encoding='utf-8') as f:
        assert f.read() == GEN.render(node), 'run: python3 scripts/gen_config.py'


@pytest.mark.parametrize('node', sorted(GEN.NODES))
def test_config_file_reads_back_as_every_default_with_its_rcl_type(node):
    # rcl types a value by its spelling (1 an integer, 1.0 and 1e-09 doubles): read back
    # through the same reader a node's --params-file goes through, each value must be the
    # spec's default with the spec's type, or the node would refuse its own file.
    module_name, lists, _, _ = GEN.NODES[node]
    module = importlib.import_module(f'piezo_flapper_ros.nodes.{module_name}')
    specs = {s.name: s for name in lists for s in getattr(module, name)}
    sections = pf.load(os.path.join(ROOT, 'config', f'{node}.yaml'))
    assert list(sections) == ['/**']
    values = {e.name: e.value for e in sections['/**']}
    assert values == {n: s.default for n, s in specs.items()}
    assert {n: type(v) for n, v in values.items()} == \
        {n: type(s.default) for n, s in specs.items()}
