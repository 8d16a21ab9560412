"""Stopping a run at SIGTERM or SIGINT at a point it can resume from.

A cluster's scheduler (SLURM, joblib's shutdown) sends SIGTERM some time before it kills a job; a
person presses Ctrl-C. While :meth:`StopRequest.installed` is active, either signal only sets a flag.
The long loops poll it at the points where their state is saved whole (the AdaptDQN trainer at its
next checkpoint, the test phase at its next block of episodes), save, and raise :class:`Interrupted`;
``train.py`` turns that into one line that says how to resume and exit status 128 + the signal's
number. A second signal stops at once (Python's default: KeyboardInterrupt or termination).
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Iterator

SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Interrupted(Exception):
    """A loop stopped at a signal after saving what resumes it; ``str()`` says where.

    Examples:
        >>> error = Interrupted(signal.SIGTERM, "after the checkpoint of batch 40")
        >>> str(error)
        'stopped by SIGTERM after the checkpoint of batch 40'
        >>> error.signum == signal.SIGTERM, error.exit_status  # train.py's exit status: 128 + 15
        (True, 143)
    """

    def __init__(self, signum: int, where: str):
        super().__init__(f"stopped by {signal.Signals(signum).name} {where}")
        self.signum = signum

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


class StopRequest:
    """A flag set by SIGTERM or SIGINT while :meth:`installed`; call it to read the signal (None: go on).

    Examples:
        >>> stop = StopRequest()
        >>> with stop.installed():
        ...     for block in range(3):
        ...         if stop() is not None:  # a signal arrived: save, then raise Interrupted
        ...             break
    """

    def __init__(self):
        self.signum: int | None = None

    def __call__(self) -> int | None:
        return self.signum

    @contextmanager
    def installed(self) -> Iterator["StopRequest"]:
        """Catch SIGTERM and SIGINT in this block (main thread only: elsewhere signals cannot be caught)."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return

        def handler(signum, frame):
            if self.signum is not None:  # asked twice: stop now
                signal.signal(signum, signal.SIG_DFL)
                if signum == signal.SIGINT:
                    raise KeyboardInterrupt
                signal.raise_signal(signum)
            self.signum = signum

        previous = {s: signal.signal(s, handler) for s in SIGNALS}
        try:
            yield self
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
