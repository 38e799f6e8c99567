"""Child processes that die with the process that started them.

A runner or test killed by a timeout must not leave nodes spinning at real-time priority
or holding a ROS domain. Linux's parent-death signal (prctl PR_SET_PDEATHSIG) does
that, but it must be set in the child, and never from a ``preexec_fn``: that runs Python
in the forked child of a parent with DDS threads, between fork and exec, where a lock
another thread held at the fork (the dynamic loader's, malloc's, a Python one) is never
released. The child would then hang before exec and ``subprocess.Popen`` wait for its
exec forever (Python's documentation warns of exactly this). Instead the command is
prefixed with a program that sets the signal after exec and execs the command in place,
so the pid is the command's and signals reach it directly.
"""

import os
import shutil
import sys

# Used where util-linux's setpriv is missing: a fresh interpreter (no threads) sets the
# signal, gives up if the parent it was started for is already gone (the signal would
# never come), and execs the command.
_PRELUDE = ('import ctypes, os, signal, sys\n'
            'ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)\n'
            'if os.getppid() != int(sys.argv[1]):\n'
            '    os._exit(1)\n'
            'os.execvp(sys.argv[2], sys.argv[2:])\n')


def die_with_parent(argv, setpriv=None):
    """Return ``argv`` wrapped so that the command is SIGKILLed when its parent exits.

    The signal follows the thread that calls Popen: spawn from a thread that outlives the
    child (the main thread, as the runners and tests do). It survives the ROS wheels'
    bootstrap re-exec (execve keeps it for binaries that are not set-user-ID).
    ``setpriv`` is the setpriv program to use (default: found on PATH; '' forces the
    Python prelude).
    """
    argv = [str(a) for a in argv]
    if not argv:
        raise ValueError('die_with_parent needs a command')
    if not sys.platform.startswith('linux'):
        return argv
    if setpriv is None:
        setpriv = shutil.which('setpriv') or ''
    if setpriv:
        return [setpriv, '--pdeathsig', 'KILL', '--', *argv]
    return [sys.executable, '-c', _PRELUDE, str(os.getpid()), *argv]
