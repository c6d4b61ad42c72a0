"""``python -m training.meta_train`` as the child of a sweep's worker, dying with it.

    python -m training.sweep_child META_TRAIN_ARGS...

A Ray worker that is killed (SIGKILL, a lost node) gets no chance to stop its child; without
this the orphaned run would go on writing its directory while the sweep retries it elsewhere.
The kernel sends the child SIGKILL when its parent dies (``PR_SET_PDEATHSIG``), and the run's
directory lock (``training.run_control.RunLock``) is released with it.
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1
#: The parent's pid, set by the parent: one that died while this process started is noticed.
PARENT_PID_VARIABLE = "FASTADAPT_SWEEP_PARENT_PID"


def die_with_parent() -> None:
    if ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != int(os.environ.get(PARENT_PID_VARIABLE, os.getppid())):
        os._exit(128 + signal.SIGKILL)  # as if the kernel had killed it


if __name__ == "__main__":
    die_with_parent()
    from training import meta_train

    meta_train.main(sys.argv[1:])
