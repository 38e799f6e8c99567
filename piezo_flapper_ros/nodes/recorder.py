"""recorder: record a run into a rosbag2 bag (piezo_flapper_ros.bag.recorder.BagRecorder).

    ros2 run piezo_flapper_ros recorder --ros-args -p output:=run1 -p storage:=mcap
        -p topics:="['measurement', 'reference', '/parameter_events']"

At start it waits for the topics, reads the full parameter set of the graph's nodes
(snapshot_nodes, over their parameter services) into run_info, and records until
Ctrl-C / SIGTERM, then closes the bag. Counters go out on ~/status
(diagnostic_msgs/DiagnosticArray) every status_period_s of wall time. An existing
output path is refused (one line on stderr, exit code 2).
"""

import json
import os
import time

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from ..bag.recorder import BagRecorder, RecorderError, snapshot_parameters
from ..ros.diagnostics import OK, status_array, WARN
from ..ros.node_runner import run_node
from ..ros.parameters import ParameterSet
from ..schema.recorder import SPECS


class RecorderNode(Node):

    def __init__(self, **kwargs):
        self.recorder = None
        super().__init__('recorder', **kwargs)
        self.params = ParameterSet(self, SPECS, self._validate)
        p = self.params
        output = p['output'] or time.strftime('rosbag2_%Y_%m_%d-%H_%M_%S')
        if os.path.lexists(output):
            # Before the snapshot and the wait for topics: refuse at once.
            raise RecorderError(f'{output} exists already; not overwriting it')
        parameters = None
        if p['snapshot']:
            names = [self._node_fq(n) for n in p['snapshot_nodes'] if n]
            parameters = snapshot_parameters(self, names, p['snapshot_timeout_s'],
                                             skip_missing=True)
            absent = [n for n in names if n not in parameters]
            if absent:
                self.get_logger().warning('no parameters from ' + ', '.join(absent))
        self.recorder = BagRecorder(
            self, output, p['topics'], p['storage'], json.loads(p['run_info']), parameters,
            wait_s=p['wait_for_topics_s'], chunk_bytes=p['chunk_bytes'],
            flush_period_s=p['flush_period_s'], depth=p['depth'])
        self.status_pub = None
        if p['status_period_s'] > 0.0:
            self.status_pub = self.create_publisher(DiagnosticArray, '~/status', 10)
            self.create_timer(p['status_period_s'], self._publish_status,
                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f'recording {len(self.recorder.topics)} topics into {output}')

    def _node_fq(self, name):
        if name.startswith('/'):
            return name
        ns = self.get_namespace().rstrip('/')
        return f'{ns}/{name}'

    def _publish_status(self):
        s = self.recorder.status()
        values = [(k, s[k]) for k in ('written', 'flushed', 'flushes')]
        values += [(f'received {t}', n) for t, n in s['received'].items()]
        self.status_pub.publish(status_array(
            self.get_clock().now().nanoseconds, self.get_fully_qualified_name(),
            OK if s['open'] else WARN, s['path'], values, 'recorder'))

    def destroy_node(self):
        # Ctrl-C / SIGTERM end the spin; the bag is finished before the node goes.
        if self.recorder is not None:
            self.recorder.close()
            st = self.recorder.status()
            # Issue 21: say where the bag is, and what to do with it.
            self.get_logger().info(
                f"bag closed: {os.path.abspath(st['path'])}, {st['written']} messages "
                f"(analyze {st['path']} --out {st['path']}_report)")
            self.recorder = None
        super().destroy_node()

    @staticmethod
    def _validate(values):
        try:
            info = json.loads(values['run_info'])
        except ValueError as e:
            return f'run_info is not JSON: {e}'
        if not isinstance(info, dict):
            return 'run_info must be a JSON object'
        # Names from a parameter file are checked before anything subscribes or asks a node:
        # rclpy would raise from deep inside create_subscription (issue 22).
        from rclpy.exceptions import NameValidationException
        from rclpy.validate_topic_name import validate_topic_name
        for kind, names, check in (('topics', values['topics'], validate_topic_name),
                                   ('snapshot_nodes', values['snapshot_nodes'],
                                    RecorderNode._check_node)):
            for name in names:
                if not name and kind == 'snapshot_nodes':
                    continue    # skipped, as the recorder does
                try:
                    check(name)
                except NameValidationException as e:
                    return f'{kind}: {name!r} is not a valid name: {" ".join(str(e).split())}'
        if '\0' in values['output']:
            return 'output: a path may not hold a NUL character'
        return ''

    @staticmethod
    def _check_node(name):
        from rclpy.validate_namespace import validate_namespace
        from rclpy.validate_node_name import validate_node_name
        ns, _, base = name.rpartition('/')
        if ns:
            validate_namespace(ns)
        validate_node_name(base)


def main(args=None):
    run_node(RecorderNode, args)


if __name__ == '__main__':
    main()
