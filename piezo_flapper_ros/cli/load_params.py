"""load_params: apply a parameter file to running nodes, one atomic set per node.

    ros2 run piezo_flapper_ros load_params params.yaml [--node /bouc_wen_compensator ...]
    load_params <file.yaml> [--node NODE ...] [--timeout S]

`ros2 param load` applies a file one value at a time, so a set that is valid only as a
whole (identify's A and d: each alone may break d > 2AB/(B+C)) ends half applied. This
sends each node's values in one set_parameters_atomically call: the node's rules see
the whole set, and a refused set leaves every value of that node as it was.

Nodes: by default each section of the file that names one node (`/plant_simulator`,
`/act2/bouc_wen_compensator`); with --node, the nodes given, each getting every section
that applies to it (`/**` too; later values win), as --params-file would. The values are
typed as rcl types a parameter file. One node after another: each node's set is atomic,
the file as a whole is not (the line says which nodes took theirs).
Exit status: 0 every node took its set, 1 a node refused its set (nothing of that set was
applied, later nodes were not tried), 2 bad input, 3 a node did not answer.
"""

import argparse
import sys

from ..executables import strip_ros_args

EXIT_OK, EXIT_REFUSED, EXIT_BAD_INPUT, EXIT_NO_ANSWER = 0, 1, 2, 3


def node_sets(path, nodes=()):
    """Return [(node fully qualified name, {parameter: value})] in the file's order.

    Raises params_file.ParamsFileError (one line) for a file rcl would refuse, a file
    without values, or a wildcard section when no --node is given.
    """
    from ..schema.params_file import applies, load, ParamsFileError
    sections = load(path)
    if not any(sections.values()):
        raise ParamsFileError(f'parameter file {path}: no parameter values')
    out = []
    if nodes:
        for node in nodes:
            fq = node if node.startswith('/') else '/' + node
            values = {}
            for section, entries in sections.items():
                if applies(section, fq):
                    values.update((e.name, e.value) for e in entries)
            if not values:
                raise ParamsFileError(f'parameter file {path}: no section applies to {fq}')
            out.append((fq, values))
        return out
    for section, entries in sections.items():
        if '*' in section:
            raise ParamsFileError(f'parameter file {path}: section {section} names no one '
                                  'node: give the nodes with --node')
        if entries:
            out.append((section, {e.name: e.value for e in entries}))
    return out


def main(argv=None):
    argv = strip_ros_args(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog='load_params', description=__doc__.split('\n')[0])
    ap.add_argument('file', help='ROS 2 parameter file (e.g. identify --out params.yaml)')
    ap.add_argument('--node', action='append', default=[],
                    help='apply to this node (fully qualified; repeat for several)')
    ap.add_argument('--timeout', type=float, default=10.0,
                    help='how long each node has to answer, s')
    args = ap.parse_args(argv)
    from ..schema.params_file import ParamsFileError
    try:
        sets = node_sets(args.file, args.node)
    except ParamsFileError as e:
        print(f'load_params: {e}', file=sys.stderr)
        return EXIT_BAD_INPUT
    from ..runner.graph import Client
    client = Client('load_params')
    done = []
    try:
        for fq, values in sets:
            try:
                ok, reason = client.set_parameters_atomically(fq, values, args.timeout)
            except TimeoutError as e:
                print(f'load_params: {fq}: {e}{_taken(done)}', file=sys.stderr)
                return EXIT_NO_ANSWER
            if not ok:
                print(f'load_params: {fq}: refused, nothing of its set applied: '
                      f'{reason or "no reason given"}{_taken(done)}', file=sys.stderr)
                return EXIT_REFUSED
            done.append(fq)
            print(f'load_params: {fq}: {len(values)} parameters set in one atomic set')
    finally:
        client.close()
    return EXIT_OK


def _taken(done):
    return f' (took theirs already: {", ".join(done)})' if done else ''


if __name__ == '__main__':
    sys.exit(main())
