"""Real-time scheduling for the bridge's and the target emulator's threads (Linux)."""

import os


def set_realtime_priority(priority):
    """Put every thread of this process under SCHED_FIFO at `priority` (Linux).

    Returns '' on success, else the reason (not permitted, not Linux): the caller runs on
    under the normal scheduler and says so. A thread created later inherits it.
    """
    if priority <= 0:
        return ''
    try:
        param = os.sched_param(int(priority))
        for tid in os.listdir('/proc/self/task'):
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, param)
    except (AttributeError, OSError) as e:
        return f'SCHED_FIFO {priority} refused: {getattr(e, "strerror", None) or e}'
    return ''
