"""What stops or refuses a training run: the signals that stop it saved, and the errors it reports."""
from __future__ import annotations

import signal
import threading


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
