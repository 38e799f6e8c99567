"""Parameters on a node: declared from schema specs, validated, then applied.

Parameters are declared from `Param` specs (schema/params.py) with a full
ParameterDescriptor (description with unit and source, range, read_only). The on-set
callback checks only the parameters this node owns, merges the proposed batch with the
current values and asks the node's `validate(merged)` for cross-parameter rules; the
post-set callback hands the applied values to the node's `apply(changed)`. Nothing is
applied in on-set, so a refused set leaves every value as it was.
"""

import math

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)

from ..schema.params import check_value


def descriptor(spec):
    """Return the ParameterDescriptor of a schema Param (description with unit and source)."""
    text = spec.description
    if spec.unit:
        text += f' [{spec.unit}]'
    constraints = []
    if spec.source:
        constraints.append(f'source: {spec.source}')
    if spec.choices:
        constraints.append('one of: ' + ', '.join(map(str, spec.choices)))
    d = ParameterDescriptor(name=spec.name, description=text, read_only=spec.read_only,
                            additional_constraints='; '.join(constraints))
    if spec.min is not None or spec.max is not None:
        if isinstance(spec.default, bool):
            pass
        elif isinstance(spec.default, int):
            d.integer_range = [IntegerRange(
                from_value=int(spec.min if spec.min is not None else -2**63),
                to_value=int(spec.max if spec.max is not None else 2**63 - 1), step=0)]
        else:
            d.floating_point_range = [FloatingPointRange(
                from_value=float(spec.min if spec.min is not None else -math.inf),
                to_value=float(spec.max if spec.max is not None else math.inf), step=0.0)]
    return d


class ParameterSet:
    """Declare `specs` on `node`, validate through `validate`, apply through `apply`.

    validate(merged: dict) -> str (a reason to refuse, '' to accept);
    apply(changed: dict) -> None, called after the values are stored.
    check: a schema.params_file.Check the specs' values in the node's --params-file
    files are checked against before they are declared (rclpy would refuse a wrong type
    or range without naming the file); None takes the one of the node's context
    (ros/node_runner.CheckedContext), if any.
    """

    def __init__(self, node, specs, validate=None, apply=None, check=None):
        if check is None:
            check = getattr(node.context, 'params_check', None)
        if check is not None:
            # A refused file ends construction half way: run_node then leaves without
            # rclpy's teardown (tearing a half-built node down crashed the process).
            check.check_specs(node.get_fully_qualified_name(), list(specs))
        self.node = node
        self.specs = {s.name: s for s in specs}
        self._validate = validate
        self._apply = apply
        self._ready = False
        for s in specs:
            node.declare_parameter(s.name, s.default, descriptor(s))
        self.values = {name: node.get_parameter(name).value for name in self.specs}
        problem = self._validate(dict(self.values)) if self._validate else ''
        if problem:
            raise ValueError(f'{node.get_name()}: invalid parameters at start: {problem}')
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)
        self._ready = True

    def __getitem__(self, name):
        return self.values[name]

    def _on_set(self, params):
        mine = [p for p in params if p.name in self.specs]
        if not mine:
            return SetParametersResult(successful=True)
        merged = dict(self.values)
        for p in mine:
            # rclpy has checked the type and range against the descriptor already; the
            # schema's checker adds what a descriptor cannot say (finite, choices).
            problem = check_value(self.specs[p.name], p.value)
            if problem:
                return SetParametersResult(successful=False, reason=f'{p.name}: {problem}')
            merged[p.name] = p.value
        problem = self._validate(merged) if self._validate else ''
        if problem:
            return SetParametersResult(successful=False, reason=problem)
        return SetParametersResult(successful=True)

    def _post_set(self, params):
        changed = {p.name: p.value for p in params if p.name in self.specs}
        if not changed:
            return
        self.values.update(changed)
        if self._apply and self._ready:
            self._apply(changed)
