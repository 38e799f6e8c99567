"""LeanExecutor: one thread, a wait set built once, subscriptions served before timers.

rclpy's SingleThreadedExecutor (9.1.2) gathers every entity of every node, enters each
handle, builds a new rcl wait set and wraps each ready callback in a Task on every
wake-up: ~1.3 ms of CPU per composed lockstep step (docs/performance.md). This executor
gathers the entities once, keeps their handles entered (so nothing it waits on can be
destroyed under it) and gathers them again only when a node adds or removes an entity
or a node is added or removed (rclpy tells an executor so through `wake()`). Each
wake-up re-adds the handles to the same wait set (rcl_wait clears the ones not ready),
waits, and runs every ready callback directly, in this order: subscriptions (one
message each, all queued when one has a backlog), services, clients, waitables (QoS
event handlers), guard conditions, timers, then tasks. QoS events (incompatible QoS,
matched; 34 handlers in the composed graph) are in the wait set at most every
EVENT_PERIOD_NS of a busy loop, not at every wake-up: an event stays pending until
taken, so its callback runs that much later at worst. Subscriptions before timers: a
drive that arrived with a tick is taken before the tick (docs/performance.md named the
opposite order as a cause of late drives).

Callback groups are not consulted: every callback runs in the spinning thread, one at
a time, which is what a mutually exclusive group asks for. A callback that returns a
coroutine, and `create_task`, run as rclpy Tasks resumed at each wake-up.

rclpy internals used (pinned to the rclpy version in requirements.txt; INTERNALS names
them and test/test_executor.py fails naming any that changed): the `_rclpy.WaitSet`
binding, the entity handles' take calls and their `__enter__`/`__exit__`,
`Subscription._callback_type` and the EventHandler's event handle.
"""

import inspect
import threading
import time

from rclpy.executors import (ConditionReachedException, Executor,
                             ExternalShutdownException, TimeoutObject)
from rclpy.exceptions import InvalidHandle, TimerCancelledError
from rclpy.event_handler import EventHandler
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerGuardCondition
from rclpy.subscription import Subscription
from rclpy.task import Task
from rclpy.timer import TimerInfo
from rclpy.utilities import timeout_sec_to_nsec

# The rclpy version whose internals this module was written against (requirements.txt).
RCLPY_VERSION = '9.1.2'
# (object, attribute) pairs this module relies on beyond rclpy's public API.
INTERNALS = (
    ('rclpy._rclpy.WaitSet', ('clear_entities', 'add_subscription', 'add_guard_condition',
                              'add_timer', 'add_client', 'add_service', 'add_event',
                              'wait', 'get_ready_entities', 'is_ready',
                              'destroy_when_not_in_use')),
    ('rclpy._rclpy.Subscription', ('take_message', 'pointer', '__enter__', '__exit__')),
    ('rclpy._rclpy.Service', ('service_take_request', 'pointer', '__enter__', '__exit__')),
    ('rclpy._rclpy.Client', ('take_response', 'pointer', '__enter__', '__exit__')),
    ('rclpy._rclpy.Timer', ('call_timer_with_info', 'is_timer_ready', 'pointer',
                            '__enter__', '__exit__')),
    ('rclpy._rclpy.GuardCondition', ('pointer', '__enter__', '__exit__')),
    ('rclpy.subscription.Subscription instance', ('_callback_type',)),
    ('rclpy.event_handler.EventHandler instance',
     ('_EventHandler__event', '_ready_to_take_data')),
)

# At most this many messages are taken from one subscription per wake-up: a queue that
# refills as fast as it drains must not keep the timers and services waiting.
MAX_TAKES_PER_WAKE = 100
# No wait is longer than this: rclpy's own signal handler shuts the context down in C
# (no Python on_shutdown callback) and its guard can fire just before, so a wait with no
# limit could miss the shutdown (seen: an echo process that ignored SIGTERM). 10 empty
# wake-ups a second cost an idle node ~1 ms of CPU per second.
MAX_WAIT_NS = 100_000_000
# QoS events join the wait set when this long has passed since they last did (and a
# wait without them is cut to that): adding and checking the composed graph's 34 at each
# wake-up took ~4 % of its thread's CPU (profiled); a status callback may wait 10 ms.
EVENT_PERIOD_NS = 10_000_000


async def _await(coro):
    return await coro


class _Entities:
    """What one wait set serves: handles (entered), callbacks keyed by handle pointer."""

    def __init__(self):
        self.entered = []       # handles entered for as long as this list lives
        self.subs = []          # (handle, Subscription)
        self.services = []      # (handle, Service)
        self.clients = []       # (handle, Client)
        self.timers = []        # (handle, Timer)
        self.guards = []        # (handle, GuardCondition or None for the executor's own)
        self.waitables = []     # any other Waitable, through the Waitable API
        self.events = []        # (event handle, EventHandler): QoS events, added directly
        # kind -> {pointer: (handle, entity)}, one dict per kind: no key tuple per lookup.
        self.by_pointer = {k: {} for k in ('subscription', 'service', 'client', 'timer',
                                           'guard_condition')}
        self.wait_set = None
        self.backlog = set()    # subscriptions that had more than one message last time
        self.ready_before = set()
        self.events_due_ns = 0  # monotonic ns from which the events join the wait again

    def finish(self):
        """Flat handle lists for the per-wake-up loop."""
        self.sub_handles = [h for h, _ in self.subs]
        self.service_handles = [h for h, _ in self.services]
        self.guard_handles = [h for h, _ in self.guards]
        self.event_handles = [h for h, _ in self.events]

    def release(self):
        if self.wait_set is not None:
            self.wait_set.destroy_when_not_in_use()
            self.wait_set = None
        entered, self.entered = self.entered, []
        for h in reversed(entered):
            try:
                h.__exit__(None, None, None)
            except Exception:   # noqa: BLE001 - a handle already gone: nothing to release
                pass


class LeanExecutor(Executor):
    """Spin nodes in the calling thread over a wait set gathered once (module docstring)."""

    def __init__(self, *, context=None):
        super().__init__(context=context)
        self._lock = threading.Lock()
        self._dirty = True
        self._my_tasks = []
        self._entities = None
        self._spinning = threading.Lock()
        self._spinner = None    # ident of the thread inside spin_once
        self._wake_guard = GuardCondition(None, None, context=self._context)
        # Wakes the wait when rclpy's own signal handlers are on (a process that did not
        # turn them off, e.g. a benchmark's echo node).
        self._signal_guard = SignalHandlerGuardCondition(self._context)
        self._timer_arg = {}    # timer callback -> name of its TimerInfo parameter or None
        # How often the entity list was gathered, and waits made: what the tests and the
        # benchmarks look at (one gathering per change, not per wake-up).
        self.rebuilds = 0
        self.wakeups = 0

    # -- what rclpy calls when entities or nodes change -------------------------------
    def wake(self):
        """Gather the entities again before the next wait (a node added or removed one)."""
        self._dirty = True
        # Nobody spinning: let go of the handles now, so an entity or node destroyed
        # next (Client.close, run_node's end) is destroyed at once, not at exit.
        if self._spinning.acquire(blocking=False):
            try:
                self._release()
            finally:
                self._spinning.release()
        self._poke()

    def add_node(self, node):
        with self._nodes_lock:
            if node in self._nodes:
                return False
            self._nodes.add(node)
        node.executor = self
        self.wake()
        return True

    def remove_node(self, node):
        with self._nodes_lock:
            if node not in self._nodes:
                return
            self._nodes.discard(node)
        self.wake()

    def _poke(self):
        # End the current wait without gathering the entities again.
        guard = self._wake_guard
        if guard is not None:
            try:
                guard.trigger()
            except InvalidHandle:
                pass

    def create_task(self, callback, *args, **kwargs):
        task = Task(callback, args, kwargs, executor=self)
        with self._lock:
            self._my_tasks.append(task)
        self._poke()
        return task

    def shutdown(self, timeout_sec=None):
        """Stop spinning; release the handles once no thread waits on them."""
        self._is_shutdown = True
        self.wake()
        if self._spinner == threading.get_ident():
            # Called from a callback: the spin releases everything as it returns.
            return True
        if timeout_sec is None or timeout_sec < 0:
            got = self._spinning.acquire()
        else:
            got = self._spinning.acquire(timeout=timeout_sec)
        if got:
            try:
                self._release()
                for name in ('_wake_guard', '_signal_guard'):
                    guard = getattr(self, name)
                    setattr(self, name, None)
                    if guard is not None:
                        guard.destroy()
            finally:
                self._spinning.release()
        with self._nodes_lock:
            self._nodes = set()
        super().shutdown(timeout_sec=0)
        return got

    def __del__(self):
        if getattr(self, '_entities', None) is not None:
            self._release()
        guard = getattr(self, '_signal_guard', None)
        if guard is not None:
            guard.destroy()
        super().__del__()

    # -- spinning ---------------------------------------------------------------------
    def spin(self):
        while self._context.ok() and not self._is_shutdown:
            self.spin_once()

    def spin_once(self, timeout_sec=None):
        """Wait for work and run every callback ready at that wake-up (or time out)."""
        self._spin_once_impl(timeout_sec)

    def _spin_once_until_future_complete(self, future, timeout_sec=None):
        self._spin_once_impl(timeout_sec, future.done)

    def spin_once_until_future_complete(self, future, timeout_sec=None):
        future.add_done_callback(lambda x: self._poke())
        self._spin_once_until_future_complete(future, timeout_sec)

    def spin_until_future_complete(self, future, timeout_sec=None):
        """Spin until `future` is done or `timeout_sec` has passed (None: no limit)."""
        future.add_done_callback(lambda x: self._poke())
        end = None if timeout_sec is None or timeout_sec < 0 else \
            time.monotonic() + timeout_sec
        while (self._context.ok() and not future.done() and not future.cancelled()
               and not self._is_shutdown):
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                return
            self._spin_once_impl(left, future.done)

    def _spin_once_impl(self, timeout_sec=None, condition=None):
        if isinstance(timeout_sec, TimeoutObject):
            timeout_sec = timeout_sec.timeout
        timeout_ns = timeout_sec_to_nsec(timeout_sec)
        # Blocking: wake() from another thread holds it for a moment (and a second
        # spinning thread waits its turn).
        self._spinning.acquire()
        self._spinner = threading.get_ident()
        try:
            self._spin_once_locked(timeout_ns, condition)
        except ConditionReachedException:
            pass
        finally:
            self._spinner = None
            if self._is_shutdown:
                self._release()
            self._spinning.release()

    def _spin_once_locked(self, timeout_ns, condition):
        now = time.monotonic_ns
        deadline = None if timeout_ns < 0 else now() + timeout_ns
        while not self._is_shutdown:
            if condition is not None and condition():
                return
            if self._run_tasks():
                return
            if self._dirty or self._entities is None:
                self._rebuild()
            left = MAX_WAIT_NS
            if deadline is not None:
                left = min(MAX_WAIT_NS, max(0, deadline - now()))
            if self._wait_and_run(left):
                return
            if deadline is not None and now() >= deadline:
                return

    def _release(self):
        ents, self._entities = self._entities, None
        if ents is not None:
            ents.release()

    def _rebuild(self):
        # Cleared first: a wake() while gathering marks the list stale again.
        self._dirty = False
        self.rebuilds += 1
        self._release()
        ents = _Entities()
        self._entities = ents

        def enter(entity):
            try:
                h = entity.handle
                h.__enter__()
            except InvalidHandle:   # destroyed meanwhile: the next wake() drops it
                return None
            ents.entered.append(h)
            return h

        for node in self.get_nodes():
            for sub in node.subscriptions:
                h = enter(sub)
                if h is not None:
                    ents.subs.append((h, sub))
                    ents.by_pointer['subscription'][h.pointer] = (h, sub)
            for srv in node.services:
                h = enter(srv)
                if h is not None:
                    ents.services.append((h, srv))
                    ents.by_pointer['service'][h.pointer] = (h, srv)
            for cli in node.clients:
                h = enter(cli)
                if h is not None:
                    ents.clients.append((h, cli))
                    ents.by_pointer['client'][h.pointer] = (h, cli)
            for tmr in node.timers:
                h = enter(tmr)
                if h is not None:
                    ents.timers.append((h, tmr))
                    ents.by_pointer['timer'][h.pointer] = (h, tmr)
            for gc in node.guards:
                h = enter(gc)
                if h is not None:
                    ents.guards.append((h, gc))
                    ents.by_pointer['guard_condition'][h.pointer] = (h, gc)
            for w in node.waitables:
                try:
                    w.__enter__()
                except InvalidHandle:
                    continue
                ents.entered.append(w)
                # Every publisher and subscription with default QoS-event callbacks has
                # EventHandlers (28 in the composed graph): their Waitable methods cost
                # more per wake-up than the events' own handles, added directly here.
                event = getattr(w, '_EventHandler__event', None) \
                    if isinstance(w, EventHandler) else None
                if event is not None:
                    ents.events.append((event, w))
                else:
                    ents.waitables.append(w)
        for gc in (self._wake_guard, self._signal_guard):
            if gc is not None:
                h = enter(gc)
                if h is not None:
                    ents.guards.append((h, None))
        ctx = self._context.handle
        ctx.__enter__()
        ents.entered.append(ctx)
        n = [len(ents.subs), len(ents.guards), len(ents.timers), len(ents.clients),
             len(ents.services), len(ents.events)]
        for w in ents.waitables:
            k = w.get_num_entities()
            n[5] += k.num_events
            n[0] += k.num_subscriptions
            n[1] += k.num_guard_conditions
            n[2] += k.num_timers
            n[3] += k.num_clients
            n[4] += k.num_services
        ents.wait_set = _rclpy.WaitSet(*n, ctx)
        ents.finish()

    def _wait_and_run(self, timeout_ns):
        """Wait once; run what is ready; True when a callback of the nodes' ran."""
        ents = self._entities
        now = time.monotonic_ns()
        events = now >= ents.events_due_ns and ents.events
        if events:
            ents.events_due_ns = now + EVENT_PERIOD_NS
        elif ents.events:
            timeout_ns = min(timeout_ns, max(0, ents.events_due_ns - now))
        ws = ents.wait_set
        ws.clear_entities()
        add = ws.add_subscription
        for h in ents.sub_handles:
            add(h)
        add = ws.add_service
        for h in ents.service_handles:
            add(h)
        for h, _ in ents.clients:
            ws.add_client(h)
        for h, _ in ents.timers:
            ws.add_timer(h)
        add = ws.add_guard_condition
        for h in ents.guard_handles:
            add(h)
        if events:
            add = ws.add_event
            event_index = [add(h) for h in ents.event_handles]
        for w in ents.waitables:
            w.add_to_wait_set(ws)
        try:
            ws.wait(timeout_ns)
        except Exception:
            # A context shut down under the wait; its on_shutdown wake usually wins.
            if not self._context.ok():
                raise ExternalShutdownException()
            raise
        self.wakeups += 1
        if self._is_shutdown:
            return False
        if not self._context.ok():
            raise ExternalShutdownException()
        by = ents.by_pointer
        ran = False
        ready = ws.get_ready_entities('subscription')
        backlog, before = ents.backlog, ents.ready_before
        subs = by['subscription']
        for p in ready:
            got = subs.get(p)
            if got is not None:
                # Drained only when it had a backlog last time or is ready again at once:
                # an empty take costs ~5 us, and in the loop a queue holds one message.
                taken = self._take(*got, p in backlog or p in before)
                if taken > 1:
                    backlog.add(p)
                else:
                    backlog.discard(p)
                ran = ran or taken > 0
        ents.ready_before = set(ready)
        for p in ws.get_ready_entities('service'):
            got = by['service'].get(p)
            if got is not None:
                ran = self._serve(*got) or ran
        for p in (ws.get_ready_entities('client') if ents.clients else ()):
            got = by['client'].get(p)
            if got is not None:
                ran = self._take_response(*got) or ran
        if events:
            for k, (_, w) in zip(event_index, ents.events):
                if ws.is_ready('event', k):
                    w._ready_to_take_data = True
                    self._run_waitable(w)
                    ran = True
        for w in ents.waitables:
            if w.is_ready(ws):
                self._run_waitable(w)
                ran = True
        for p in ws.get_ready_entities('guard_condition'):
            got = by['guard_condition'].get(p)
            if got is not None:
                # A node's guard (ShutdownSignals' among them) counts as work: spin_once
                # returns so its caller can look at what the guard signalled.
                ran = True
                gc = got[1]
                if gc.callback:
                    self._result(gc.callback())
        for p in (ws.get_ready_entities('timer') if ents.timers else ()):
            got = by['timer'].get(p)
            if got is not None:
                ran = self._call_timer(*got) or ran
        return self._run_tasks() or ran

    # -- one entity each ----------------------------------------------------------------
    def _take(self, handle, sub, drain):
        """Take one message (all queued, up to MAX_TAKES_PER_WAKE, when drain); count."""
        raw, taken = sub.raw, 0
        with_info = sub._callback_type is not Subscription.CallbackType.MessageOnly
        for _ in range(MAX_TAKES_PER_WAKE if drain else 1):
            try:
                got = handle.take_message(sub.msg_type, raw)
            except InvalidHandle:
                return taken
            if got is None:
                return taken
            taken += 1
            self._result(sub.callback(*got) if with_info else sub.callback(got[0]))
        return taken

    def _serve(self, handle, srv):
        try:
            request, header = handle.service_take_request(srv.srv_type.Request)
        except InvalidHandle:
            return False
        if header is None:
            return False
        response = srv.callback(request, srv.srv_type.Response())
        if inspect.iscoroutine(response):
            async def reply(coro=response):
                srv.send_response(await coro, header)
            self.create_task(reply)
        else:
            srv.send_response(response, header)
        return True

    def _take_response(self, handle, cli):
        try:
            header, response = handle.take_response(cli.srv_type.Response)
        except InvalidHandle:
            return False
        if header is None:
            return False
        try:
            future = cli.get_pending_request(header.request_id.sequence_number)
        except KeyError:    # the request was cancelled
            return True
        future.set_result(response)
        return True

    def _call_timer(self, handle, tmr):
        try:
            # rcl may report a cancelled timer as ready (the check rclpy makes too).
            if not handle.is_timer_ready():
                return False
            info = handle.call_timer_with_info()
        except (InvalidHandle, TimerCancelledError):
            return False
        callback = tmr.callback
        if not callback:
            return True
        arg = self._timer_arg.get(callback, False)
        if arg is False:
            arg = self._timer_arg[callback] = next(
                (p.name for p in inspect.signature(callback).parameters.values()
                 if p.annotation is TimerInfo), None)
        if arg is None:
            self._result(callback())
        else:
            self._result(callback(**{arg: TimerInfo(
                expected_call_time=info['expected_call_time'],
                actual_call_time=info['actual_call_time'],
                clock_type=tmr.clock.clock_type)}))
        return True

    def _run_waitable(self, w):
        data = w.take_data()
        task = Task(w.execute, (data,), executor=self)
        task()
        if not task.done():
            with self._lock:
                self._my_tasks.append(task)
        elif task.exception() is not None:
            raise task.exception()

    def _result(self, value):
        # A coroutine callback goes on as a task; anything else is done.
        if value is not None and inspect.iscoroutine(value):
            task = Task(_await, (value,), executor=self)
            task()
            if not task.done():
                with self._lock:
                    self._my_tasks.append(task)

    def _run_tasks(self):
        if not self._my_tasks:
            return False
        with self._lock:
            tasks = list(self._my_tasks)
        # Only a task that finished counts as work: one still awaiting a future is
        # resumed at every wake-up, but must not turn the wait into a busy loop.
        ran = False
        for task in tasks:
            if not task.done() and not task.executing():
                task()
                ran = ran or task.done()
        with self._lock:
            self._my_tasks = [t for t in self._my_tasks if not t.done()]
        for task in tasks:
            if task.done() and task.exception() is not None:
                raise task.exception()
        return ran
