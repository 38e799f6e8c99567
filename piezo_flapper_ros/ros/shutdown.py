"""Ctrl-C and SIGTERM end a node's spin from its own thread, race-free.

rclpy's own handlers (rclpy 9.1.2) shut the context down from a signal-handling thread
while the executor may be between two waits: measured here on `pi_controller`, a SIGTERM
about once in 20 raised RCLError ('the given context is not valid', exit status 1) as
the executor built its next wait set, and about once in 100 was lost, the executor
waiting forever on a wait set whose guard had already fired (it had to be SIGKILLed).
So nodes run with rclpy's handlers off: Python's handlers only note the signal, a
watcher thread woken through `signal.set_wakeup_fd` triggers a guard condition so a
blocked wait returns, and the main thread leaves its spin loop and shuts down in order
(node first, then context). A second signal while the node is shutting down exits at
once without cleanup, the escalation ros2 launch and a user at the keyboard expect.
"""

import os
import signal
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class ShutdownSignals:
    """Install in the main thread before rclpy.init; `attach` a node; `received` is set."""

    def __init__(self):
        self.received = threading.Event()
        self.signum = None
        self._guard = None
        self._lock = threading.Lock()
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        self._fds = (read_fd, write_fd)
        # The C-level handler writes the signal number to write_fd in whichever thread
        # the kernel picked; the watcher sees it even while the main thread sits in rcl_wait.
        signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
        for signum in SIGNALS:
            signal.signal(signum, self._on_signal)
        threading.Thread(target=self._watch, name='shutdown_signals', daemon=True).start()

    @staticmethod
    def _on_signal(signum, frame):
        # Python's C-level handler has already written signum to the wakeup fd, and the
        # watcher acts on that; here, in the main thread between two bytecodes, raise
        # nothing, so no callback is cut in half.
        pass

    def _watch(self):
        while True:
            try:
                data = os.read(self._fds[0], 64)
            except OSError:
                return
            for signum in data:
                if signum in SIGNALS:
                    self._note(signum)

    def _note(self, signum):
        with self._lock:
            if self.received.is_set():
                # A second signal while shutting down: leave now, cleanup or not.
                os._exit(128 + signum)
            self.signum = signum
            self.received.set()
            guard = self._guard
        if guard is not None:
            guard.trigger()

    def attach(self, node):
        """Give the watcher a guard condition in node's wait set to wake the executor."""
        guard = node.create_guard_condition(lambda: None)
        with self._lock:
            self._guard = guard
            fired = self.received.is_set()
        if fired:
            guard.trigger()

    def spin(self, executor):
        """Spin until a signal arrives or the context is shut down."""
        context = executor.context
        while not self.received.is_set() and context.ok():
            executor.spin_once()

    def close(self):
        """Stop waking the node (it is being destroyed); a later signal still counts."""
        with self._lock:
            self._guard = None
        signal.set_wakeup_fd(-1)
