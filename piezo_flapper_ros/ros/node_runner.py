"""How a node process runs: its executor, its parameter-file check, init, spin, shutdown."""

from rclpy.context import Context


def make_executor(context=None):
    """Return the executor nodes spin in, chosen by PFR_EXECUTOR (default lean).

    lean: ros/executor.py's LeanExecutor (wait set gathered once, subscriptions before
    timers; docs/performance.md). single: rclpy's SingleThreadedExecutor, kept for
    comparison. events: rclpy.experimental.EventsExecutor, topic-only benchmarks: with
    rclpy 9.1.2 a node it spins does not answer its parameter services. Never
    MultiThreadedExecutor: it stalls on this kind of machine (docs/performance.md).
    """
    import os
    choice = os.environ.get('PFR_EXECUTOR', 'lean')
    if choice == 'events':
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor(context=context)
        except ImportError:
            pass
    if choice == 'single':
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)
    from .executor import LeanExecutor
    return LeanExecutor(context=context)


class CheckedContext(Context):
    """A context carrying the parameter-file check of the arguments it is initialised with.

    Every ParameterSet of a node built in it checks its specs against those files; a
    node built in another context (graph.py's, a test's) is not checked.
    """

    def __init__(self, params_check):
        super().__init__()
        self.params_check = params_check


def run_node(node_cls, args=None):
    """Run a node as main(): init, spin, shut down cleanly on Ctrl-C or SIGTERM.

    Its --params-file files are checked first (schema/params_file.py): a missing or
    unparsable file, or a key, type, range or choice the node does not declare, ends the
    process before it spins with one line on stderr and exit status 2 (docs/faults.md).
    SIGINT and SIGTERM end the spin through ros/shutdown.py, not rclpy's handlers,
    whose shutdown from another thread could raise or be lost mid-wait.
    """
    import os
    import sys
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions
    from ..schema.params_file import Check, ParamsFileError
    from .shutdown import ShutdownSignals
    label = node_cls.__module__.rsplit('.', 1)[-1]
    if label == '__main__':     # python -m piezo_flapper_ros.nodes.<node>
        label = os.path.splitext(os.path.basename(sys.argv[0]))[0]
    signals = ShutdownSignals()
    try:
        context = CheckedContext(Check(sys.argv if args is None else args))
        rclpy.init(args=args, context=context,
                   signal_handler_options=SignalHandlerOptions.NO)
    except ParamsFileError as e:
        print(f'{label}: {e}', file=sys.stderr)
        sys.exit(2)
    except Exception as e:   # noqa: BLE001 - rcl refused the arguments: one line too
        print(f'{label}: {str(e).splitlines()[0]}', file=sys.stderr)
        sys.exit(2)
    node = executor = None
    spinning = False
    try:
        node = node_cls(context=context)
        context.params_check.finish(node)
        signals.attach(node)
        executor = make_executor(context)
        executor.add_node(node)
        spinning = True
        signals.spin(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, ParameterException) as e:
        # A bad parameter file or --ros-args value: one line, no traceback.
        text = str(e) if isinstance(e, ParamsFileError) else f'{node_cls.__name__}: {e}'
        print(' '.join(text.split()), file=sys.stderr)
        if not spinning:
            # Refused before it ever ran: leave now, status 2 for certain; rclpy's
            # teardown of a half-built node can crash (docs/faults.md, "A bad
            # --params-file").
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(2)
        sys.exit(2)
    finally:
        if executor is not None:
            # Lets go of the node's handles first (LeanExecutor keeps them entered).
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        signals.close()
