"""The one worker process in which background GP hyperparameter refits run (`gp_refit: background`).

OS plumbing, kept out of the controller: a spawned process at idle scheduling priority that ignores Ctrl-C
and ends with its parent.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time
import types
from concurrent.futures import ProcessPoolExecutor

# One worker for every controller in the process: hyperparameter fits queue rather than compete
# with the control loops for the cores.
_REFIT_POOL: ProcessPoolExecutor | None = None
PARENT_POLL_S = 1.0  # [s] how often the refit worker checks that its parent is alive


def refit_pool() -> ProcessPoolExecutor:
    """The one worker process of background refits, started on first use.

    A process, not a thread: a refit is ~30-60 ms of Python and numpy, and a thread's share of the GIL
    delayed the control steps beside it (solve median +1.5 ms, max 10 -> 24 ms, measured). Spawned,
    not forked: the parent may be running DDS threads.
    """
    global _REFIT_POOL
    if _REFIT_POOL is None:
        _REFIT_POOL = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context('spawn'),
                                          initializer=_init_refit_worker)
        # The worker starts in the first submit. Spawned, it imports the parent's __main__ first: a script
        # without an `if __name__ == '__main__':` guard ran anew in it (its files written again), and died
        # when it started a worker of its own, the refit 'failed'. A refit needs nothing of __main__.
        main = sys.modules['__main__']
        sys.modules['__main__'] = types.ModuleType('__main__')
        try:
            _REFIT_POOL.submit(int)
        finally:
            sys.modules['__main__'] = main
    return _REFIT_POOL


def _init_refit_worker() -> None:
    """Ctrl-C is the parent's to handle; a refit takes only the CPU the control path leaves; and the
    worker ends with its parent.

    SCHED_IDLE, not a nice value: nodes started in their own sessions are scheduled per session
    (autogroup), where nice ranks a process only against its own session, so a niced worker still
    took a session's full share of the cores from perception and the sim. An idle-policy task gives
    way to any other at once.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), name='refit-parent-watch', daemon=True).start()


def _exit_with_parent(parent: int) -> None:
    """A controller killed by SIGKILL (or the OOM killer) cannot shut its pool down: its worker and
    ~300 MB stayed behind for good, one per kill. Re-parented, the worker exits by itself."""
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    os._exit(0)


def stop_background_refits() -> None:
    """End the refit worker now (a dead one is cleared); a refit in flight is dropped, the GP keeps its
    hyperparameters, and the next refit starts a new worker.

    Call it before the process exits: at exit, Python joins the worker, which finishes its refit
    first, and at SCHED_IDLE on busy cores that took as long as the cores stayed busy (38 s in a test
    with three busy loops; a node that did not stop on Ctrl-C).
    """
    global _REFIT_POOL
    pool, _REFIT_POOL = _REFIT_POOL, None
    if pool is None:
        return
    # The pool's only handle on its workers before Python 3.14's terminate_workers().
    for process in list(getattr(pool, '_processes', {}).values()):
        process.terminate()
    pool.shutdown(wait=True, cancel_futures=True)
