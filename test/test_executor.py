"""LeanExecutor (ros/executor.py): serves every kind of entity, gathers them once per change.

Each test spins its own Context in this process. Nothing is timed against the wall
clock: the tests wait for what they need with a generous deadline and then assert on
what the executor recorded (its rebuild and wake-up counters, the callbacks' order).
"""

import importlib.metadata
import os
import re
import threading
import time

import pytest
import rclpy
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters, SetParameters
from rclpy.context import Context
from rclpy.event_handler import EventHandler, SubscriptionEventCallbacks
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.timer import TimerInfo
from std_msgs.msg import Float64

from piezo_flapper_ros.ros.node_runner import make_executor
from piezo_flapper_ros.ros import executor as lean
from piezo_flapper_ros.ros.executor import LeanExecutor

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEADLINE_S = 30.0   # generous: a loaded 2-core host; everything here takes ms idle


@pytest.fixture
def ctx():
    c = Context()
    rclpy.init(context=c)
    yield c
    rclpy.try_shutdown(context=c)


def spin_until(executor, predicate, timeout=DEADLINE_S):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, 'condition not reached'
        executor.spin_once(timeout_sec=0.05)


def test_pinned_rclpy_and_the_internals_it_uses_exist():
    # The executor uses rclpy internals (module docstring): on another rclpy this test
    # is the one that says which, before any node misbehaves.
    with open(os.path.join(ROOT, 'requirements.txt')) as f:
        pin = re.search(r'^ros-rclpy==(\S+)', f.read(), re.M).group(1)
    assert lean.RCLPY_VERSION == pin
    installed = importlib.metadata.version('ros-rclpy')
    assert installed == pin, (
        f'rclpy {installed} installed, LeanExecutor is pinned to {pin}: check its '
        f'internals against the new rclpy: {lean.INTERNALS}')
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    missing = []
    for owner, names in lean.INTERNALS:
        if owner.startswith('rclpy._rclpy.'):
            obj = getattr(_rclpy, owner.rsplit('.', 1)[1], None)
            missing += [f'{owner}.{n}' for n in names if obj is None or not hasattr(obj, n)]
    assert not missing, f'rclpy internals LeanExecutor needs are gone: {missing}'


def test_internal_instance_attributes_exist(ctx):
    node = rclpy.create_node('probe', context=ctx)
    sub = node.create_subscription(Float64, 't', lambda m: None, 1)
    assert hasattr(sub, '_callback_type'), \
        'rclpy Subscription._callback_type is gone: LeanExecutor needs it'
    # Default QoS-event callbacks: the subscription has EventHandler waitables.
    handlers = [w for w in node.waitables if isinstance(w, EventHandler)]
    assert handlers
    for name in ('_EventHandler__event', '_ready_to_take_data'):
        assert all(hasattr(w, name) for w in handlers), \
            f'rclpy EventHandler.{name} is gone: LeanExecutor needs it'
    node.destroy_node()


def test_make_executor_default_is_lean_and_single_stays_selectable(monkeypatch, ctx):
    monkeypatch.delenv('PFR_EXECUTOR', raising=False)
    assert isinstance(make_executor(ctx), LeanExecutor)
    monkeypatch.setenv('PFR_EXECUTOR', 'single')
    assert type(make_executor(ctx)) is SingleThreadedExecutor


def test_timers_fire_with_and_without_timer_info(ctx):
    node = rclpy.create_node('timers', context=ctx)
    plain, infos = [], []
    node.create_timer(0.01, lambda: plain.append(1))

    def with_info(info: TimerInfo):
        infos.append(info)
    node.create_timer(0.01, with_info)
    ex = LeanExecutor(context=ctx)
    ex.add_node(node)
    spin_until(ex, lambda: len(plain) >= 5 and len(infos) >= 5)
    # The expected call times of one timer advance by its period (10 ms), exactly.
    steps = {(b.expected_call_time.nanoseconds - a.expected_call_time.nanoseconds)
             for a, b in zip(infos, infos[1:])}
    assert all(s > 0 and s % 10_000_000 == 0 for s in steps), steps
    # Two timers, no entity added: the list was gathered once.
    assert ex.rebuilds == 1
    ex.shutdown()
    node.destroy_node()


def test_subscriptions_before_timers_in_one_wakeup(ctx):
    # A timer always due and a message waiting: in every wake-up that serves both, the
    # message goes first (docs/performance.md: the opposite order made drives late).
    src = rclpy.create_node('src', context=ctx)
    dst = rclpy.create_node('dst', context=ctx)
    pub = src.create_publisher(Float64, 'order', 10)
    log = []
    dst.create_timer(0.001, lambda: log.append(('timer', wake[0])))
    dst.create_subscription(Float64, 'order', lambda m: log.append(('sub', wake[0])), 10)
    ex = LeanExecutor(context=ctx)
    ex.add_node(src)
    ex.add_node(dst)
    wake = [0]
    spin_until(ex, lambda: pub.get_subscription_count() > 0)
    both = 0
    deadline = time.monotonic() + DEADLINE_S
    while both < 5 and time.monotonic() < deadline:
        wake[0] += 1
        log.clear()
        pub.publish(Float64(data=1.0))
        time.sleep(0.02)    # the message and the timer both ready before the wait
        ex.spin_once(timeout_sec=1.0)
        kinds = [k for k, w in log if w == wake[0]]
        if 'sub' in kinds and 'timer' in kinds:
            both += 1
            assert kinds.index('sub') < kinds.index('timer'), kinds
    assert both == 5, f'only {both} wake-ups served a message and the timer together'
    ex.shutdown()
    src.destroy_node()
    dst.destroy_node()


def test_entities_gathered_once_and_again_on_add_and_remove(ctx):
    src = rclpy.create_node('src', context=ctx)
    dst = rclpy.create_node('dst', context=ctx)
    pub = src.create_publisher(Float64, 'x', 100)
    first, second = [], []
    dst.create_subscription(Float64, 'x', lambda m: first.append(m.data), 100)
    ex = LeanExecutor(context=ctx)
    ex.add_node(src)
    ex.add_node(dst)
    spin_until(ex, lambda: pub.get_subscription_count() == 1)
    ex.spin_once(timeout_sec=0.01)
    before = ex.rebuilds
    assert before == 1
    for k in range(50):
        pub.publish(Float64(data=float(k)))
    spin_until(ex, lambda: len(first) == 50)
    # 50 messages, no entity changed: no new gathering.
    assert ex.rebuilds == before
    assert first == [float(k) for k in range(50)]   # in order, none lost (depth 100)
    sub2 = dst.create_subscription(Float64, 'x', lambda m: second.append(m.data), 100)
    spin_until(ex, lambda: pub.get_subscription_count() == 2)
    ex.spin_once(timeout_sec=0.01)   # discovery needs no spin; the gathering does
    assert ex.rebuilds == before + 1
    pub.publish(Float64(data=7.0))
    spin_until(ex, lambda: second == [7.0] and len(first) == 51)
    dst.destroy_subscription(sub2)
    spin_until(ex, lambda: pub.get_subscription_count() == 1)
    ex.spin_once(timeout_sec=0.01)
    assert ex.rebuilds == before + 2
    pub.publish(Float64(data=8.0))
    spin_until(ex, lambda: len(first) == 52)
    assert second == [7.0]   # the destroyed subscription is served no more
    ex.remove_node(dst)
    pub.publish(Float64(data=9.0))
    ex.spin_once(timeout_sec=0.2)
    assert first[-1] == 8.0 and ex.rebuilds == before + 3
    ex.shutdown()
    src.destroy_node()
    dst.destroy_node()


def test_destroying_an_entity_while_the_executor_waits(ctx):
    # The handles stay entered while listed: a subscription destroyed from another thread
    # during the wait is released only by the spinning thread, after the wait.
    node = rclpy.create_node('n', context=ctx)
    sub = node.create_subscription(Float64, 'y', lambda m: None, 1)
    ex = LeanExecutor(context=ctx)
    ex.add_node(node)
    ex.spin_once(timeout_sec=0.01)
    t = threading.Thread(target=lambda: (time.sleep(0.1), node.destroy_subscription(sub)))
    t.start()
    ex.spin_once(timeout_sec=5.0)
    t.join()
    ex.spin_once(timeout_sec=0.01)
    assert list(node.subscriptions) == []
    ex.shutdown()
    node.destroy_node()


def _client_side(ctx_client, srv_type, name, request):
    node = rclpy.create_node('asker', context=ctx_client)
    ex = SingleThreadedExecutor(context=ctx_client)
    ex.add_node(node)
    cli = node.create_client(srv_type, name)
    return node, ex, cli


def test_parameter_services_answer_every_call_while_the_node_is_busy(ctx):
    # The node also runs a 1 kHz timer and takes a stream of messages: the parameter
    # services must answer all calls (EventsExecutor answered 0 of 20 here).
    node = rclpy.create_node('server', context=ctx, parameter_overrides=[
        Parameter('gain', value=1.5)], automatically_declare_parameters_from_overrides=True)
    ticks = []
    node.create_timer(0.001, lambda: ticks.append(1))
    pub = node.create_publisher(Float64, 'busy', 10)
    node.create_subscription(Float64, 'busy', lambda m: pub.publish(m), 10)
    ex = LeanExecutor(context=ctx)
    ex.add_node(node)
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            ex.spin_once(timeout_sec=0.1)
    thread = threading.Thread(target=spin)
    thread.start()
    pub.publish(Float64(data=0.0))
    c2 = Context()
    rclpy.init(context=c2)
    try:
        asker = rclpy.create_node('asker', context=c2)
        aex = SingleThreadedExecutor(context=c2)
        aex.add_node(asker)
        get = asker.create_client(GetParameters, '/server/get_parameters')
        put = asker.create_client(SetParameters, '/server/set_parameters')
        describe = asker.create_client(DescribeParameters, '/server/describe_parameters')
        for c in (get, put, describe):
            assert c.wait_for_service(timeout_sec=DEADLINE_S)
        answered = 0
        for k in range(20):
            value = 2.0 + k
            req = SetParameters.Request(parameters=[
                Parameter('gain', value=value).to_parameter_msg()])
            f = put.call_async(req)
            aex.spin_until_future_complete(f, timeout_sec=DEADLINE_S)
            assert f.done() and f.result().results[0].successful
            f = get.call_async(GetParameters.Request(names=['gain']))
            aex.spin_until_future_complete(f, timeout_sec=DEADLINE_S)
            assert f.done() and f.result().values[0].double_value == value
            answered += 1
        f = describe.call_async(DescribeParameters.Request(names=['gain']))
        aex.spin_until_future_complete(f, timeout_sec=DEADLINE_S)
        assert f.result().descriptors[0].type == ParameterType.PARAMETER_DOUBLE
        assert answered == 20
        assert node.get_parameter('gain').value == 21.0
        asker.destroy_node()
    finally:
        rclpy.try_shutdown(context=c2)
        stop.set()
        thread.join(DEADLINE_S)
        ex.shutdown()
        node.destroy_node()
    assert ticks   # the timer went on meanwhile


def test_client_futures_complete_under_the_lean_executor(ctx):
    server = rclpy.create_node('server', context=ctx)
    asker = rclpy.create_node('asker', context=ctx)
    ex = LeanExecutor(context=ctx)
    ex.add_node(server)
    ex.add_node(asker)
    cli = asker.create_client(ListParameters, '/server/list_parameters')
    spin_until(ex, cli.service_is_ready)
    done = []
    f = cli.call_async(ListParameters.Request())
    f.add_done_callback(lambda fut: done.append(fut.result()))
    ex.spin_until_future_complete(f, timeout_sec=DEADLINE_S)
    assert f.done() and 'use_sim_time' in f.result().result.names
    spin_until(ex, lambda: done)
    ex.shutdown()
    server.destroy_node()
    asker.destroy_node()


def test_guard_condition_from_another_thread_runs_its_callback_and_returns(ctx):
    node = rclpy.create_node('g', context=ctx)
    seen = []
    gc = node.create_guard_condition(lambda: seen.append(threading.get_ident()))
    ex = LeanExecutor(context=ctx)
    ex.add_node(node)
    ex.spin_once(timeout_sec=0.01)
    threading.Timer(0.1, gc.trigger).start()
    spin_until(ex, lambda: seen)
    assert seen == [threading.get_ident()]   # run by the spinning thread, once
    ex.shutdown()
    node.destroy_node()


def test_qos_event_handlers_are_served(ctx):
    # A best-effort publisher and a reliable subscription: the subscription's
    # incompatible-QoS event handler (a Waitable) must run.
    node = rclpy.create_node('qos', context=ctx)
    events = []
    node.create_subscription(
        Float64, 'q', lambda m: None, QoSProfile(depth=1,
                                                 reliability=ReliabilityPolicy.RELIABLE),
        event_callbacks=SubscriptionEventCallbacks(incompatible_qos=events.append))
    node.create_publisher(Float64, 'q', QoSProfile(
        depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
    ex = LeanExecutor(context=ctx)
    ex.add_node(node)
    spin_until(ex, lambda: events)
    assert events[0].total_count >= 1
    ex.shutdown()
    node.destroy_node()


def test_tasks_and_coroutine_callbacks(ctx):
    node = rclpy.create_node('t', context=ctx)
    ex = LeanExecutor(context=ctx)
    ex.add_node(node)
    out = []

    async def job(x):
        out.append(x)
        return x * 2
    task = ex.create_task(job, 21)
    ex.spin_until_future_complete(task, timeout_sec=DEADLINE_S)
    assert task.result() == 42 and out == [21]

    async def on_tick():
        out.append('tick')
    timer = node.create_timer(0.01, on_tick)
    spin_until(ex, lambda: 'tick' in out)
    timer.cancel()
    ex.shutdown()
    node.destroy_node()


def test_shutdown_from_another_thread_ends_spin(ctx):
    node = rclpy.create_node('s', context=ctx)
    ex = LeanExecutor(context=ctx)
    ex.add_node(node)
    thread = threading.Thread(target=ex.spin)
    thread.start()
    time.sleep(0.1)
    assert ex.shutdown(timeout_sec=DEADLINE_S)
    thread.join(DEADLINE_S)
    assert not thread.is_alive()
    node.destroy_node()


def test_context_shutdown_ends_spin(ctx):
    node = rclpy.create_node('s', context=ctx)
    ex = LeanExecutor(context=ctx)
    ex.add_node(node)
    ended = []

    def spin():
        try:
            ex.spin()
        except rclpy.executors.ExternalShutdownException:
            pass
        ended.append(1)
    thread = threading.Thread(target=spin)
    thread.start()
    time.sleep(0.1)
    rclpy.try_shutdown(context=ctx)
    thread.join(DEADLINE_S)
    assert ended == [1]
    ex.shutdown()
    node.destroy_node()


def test_handles_let_go_when_nobody_spins(ctx):
    # The executor keeps handles entered between waits; an entity destroyed while no
    # thread spins must be destroyed at once, not when the executor is collected.
    node = rclpy.create_node('n', context=ctx)
    sub = node.create_subscription(Float64, 'z', lambda m: None, 1)
    ex = LeanExecutor(context=ctx)
    ex.add_node(node)
    ex.spin_once(timeout_sec=0.01)
    assert ex.rebuilds == 1
    handle = sub.handle
    node.destroy_subscription(sub)
    # A destroyed rcl handle reads pointer 0 (one still entered keeps its address).
    assert handle.pointer == 0
    ex.shutdown()
    node.destroy_node()


def test_entity_added_from_another_thread_while_spinning(ctx):
    # Composed graph: the runner's thread adds entities to nodes the executor thread
    # spins; the spin goes on and serves the new entity.
    src = rclpy.create_node('src', context=ctx)
    dst = rclpy.create_node('dst', context=ctx)
    pub = src.create_publisher(Float64, 'w', 10)
    ex = LeanExecutor(context=ctx)
    ex.add_node(src)
    ex.add_node(dst)
    errors, got = [], []

    def spin():
        try:
            ex.spin()
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)
    thread = threading.Thread(target=spin)
    thread.start()
    for _ in range(20):
        # Each wake() from this thread races the spinning thread's next spin_once.
        node_timer = dst.create_timer(10.0, lambda: None)
        dst.destroy_timer(node_timer)
    dst.create_subscription(Float64, 'w', lambda m: got.append(m.data), 10)
    deadline = time.monotonic() + DEADLINE_S
    while not got and time.monotonic() < deadline:
        pub.publish(Float64(data=3.0))
        time.sleep(0.05)
    ex.shutdown(timeout_sec=DEADLINE_S)
    thread.join(DEADLINE_S)
    assert not errors and got and got[0] == 3.0
    src.destroy_node()
    dst.destroy_node()
