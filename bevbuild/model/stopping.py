"""When a run stops early: its time budget, and Ctrl-C honoured between steps.

The stop decision is a code (0: go on) so that rank 0's can be shared with every process in
the step's one collective (`ddp.agree`)."""

from __future__ import annotations

import signal
import threading
import time

STOP_TIME, STOP_CTRL_C = 1, 2  # why training stops after this step (0: it does not)


class CtrlCBetweenSteps:
    """While training: the first Ctrl-C (SIGINT) is noted and honoured after the current
    step, so the checkpoint saved is that of a complete step; a second one interrupts at
    once. Only in the main thread, where Python delivers signals."""

    def __init__(self):
        self.asked = False
        self._previous = None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._note)

    def _note(self, signum, frame) -> None:
        if self.asked:
            raise KeyboardInterrupt
        self.asked = True

    def stop_code(self, deadline: float) -> int:
        """Whether to stop after this step, and why (see `ddp.agree`)."""
        if self.asked:
            return STOP_CTRL_C
        return STOP_TIME if time.monotonic() >= deadline else 0

    def restore(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
