"""What stops or refuses a training run: the signals that stop it saved, and the errors it reports."""
from __future__ import annotations

import fcntl
import os
import signal
import sys
import threading
from pathlib import Path


def run_command(main) -> None:
    """Runs the ``main`` of a ``python -m`` command that trains nothing (an evaluation, a report):
    Ctrl-C ends it with one line and the shell's status for it, 130, rather than a traceback."""
    try:
        main()
    except KeyboardInterrupt:
        spec = sys.modules["__main__"].__spec__  # None when run as a script path
        print(f"{f'python -m {spec.name}' if spec else Path(sys.argv[0]).name}: interrupted", file=sys.stderr)
        raise SystemExit(130) from None


class TrainingStopped(Exception):
    """A signal stopped the run after an iteration; its state was saved there."""

    def __init__(self, signum: int, frames: int):
        super().__init__(f"stopped by {signal.Signals(signum).name} at {frames:,} frames, saved")
        self.signum, self.frames = signum, frames


class StopOnSignal:
    """While active, SIGINT and SIGTERM ask the training loop to stop after its current iteration;
    a second signal gets the handler that was there before (Ctrl-C's KeyboardInterrupt). A signal
    the process ignores (SIGINT in a shell's background job) stays ignored."""

    def __init__(self, log):
        self.signum, self._log, self._previous = None, log, {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():  # only there can Python take signals
            for signum in (signal.SIGINT, signal.SIGTERM):
                if signal.getsignal(signum) is not signal.SIG_IGN:
                    self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.signum is not None:
            self.__exit__()
            signal.raise_signal(signum)
            return
        self.signum = signum
        self._log(f"{signal.Signals(signum).name}: stopping after this iteration, with a save "
                  "(again to stop at once, from the last save)")

    def __exit__(self, *exc_info):
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}


class RunSetupError(Exception):
    """The run cannot start: a bad config, checkpoint or training state. Nothing was written."""


class RunBusy(RunSetupError):
    """Another process is training in the run directory."""

    #: The exit status a refused command ends with: EX_TEMPFAIL, try again once the other stops.
    EXIT_STATUS = 75


class RunLock:
    """Holds an exclusive lock on a run directory (created if missing) while a process trains in
    it, so that two processes never write one run: a second ``--resume`` of a live run, or a
    sweep's retry of a run whose first worker has not died yet, is refused. The kernel drops the
    lock when the holder exits, however it exits, so a killed run leaves no stale lock. It locks
    the directory itself, which adds no file to the run; one it made and nothing filled (a run
    that could not start) it removes again. A sweep's driver holds its directory the same way
    (``doing`` names what the holder does there)."""

    def __init__(self, run_dir: Path, doing: str = "training"):
        self.run_dir, self.doing = Path(run_dir), doing
        self._fd: int | None = None
        self._made = False

    def __enter__(self) -> "RunLock":
        self._made = not self.run_dir.exists()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.run_dir, os.O_RDONLY | os.O_DIRECTORY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            self._made = False
            raise RunBusy(f"another process is {self.doing} in {self.run_dir}; wait for it to stop, "
                          "or stop it, first") from None
        self._fd = fd
        return self

    def __exit__(self, *exc_info) -> None:
        if self._fd is not None:
            if self._made and not any(self.run_dir.iterdir()):
                self.run_dir.rmdir()
            os.close(self._fd)  # closing the last descriptor releases the lock
            self._fd = None
