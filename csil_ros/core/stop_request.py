"""
SIGINT and SIGTERM as a request to stop at the next safe point, for hours-long training loops.

A killed run loses everything since its last periodic checkpoint (5000 steps of a locomotion
run here are ~9 minutes). Inside `with StopRequest() as stop:` the first signal only sets the
flag; the loop checks `if stop:`, checkpoints and raises RunStopped. A second signal acts as
usual (KeyboardInterrupt for SIGINT, termination for SIGTERM), so a hung loop can still be
killed. `timeout 2h csil-ros ...` therefore stops a run cleanly at a wall-clock budget.
"""

import signal
import threading

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class RunStopped(Exception):
    """A run stopped on request, what it finished checkpointed; the same command resumes it."""

    def __init__(self, signum: int, env_steps: int, budget: int, checkpoint_dir,
                 phase: str = '', phase_done: int = 0, phase_steps: int = 0):
        name = signal.Signals(signum).name
        if not phase:
            text = (f'stopped by {name} at step {env_steps} of {budget}; checkpoint written to '
                    f'{checkpoint_dir}: the same command resumes from here')
        else:
            text = (f'stopped by {name} in {phase} at step {phase_done} of {phase_steps}; '
                    f'checkpoint written to {checkpoint_dir}: the same command continues '
                    f'{phase} from there')
        super().__init__(text)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        """Return the shell's code for death by this signal (130 SIGINT, 143 SIGTERM)."""
        return 128 + self.signum


class StopRequest:
    """Context manager: the first SIGINT/SIGTERM sets the flag, the handlers are then restored."""

    def __init__(self):
        self.signum = None
        self._previous = {}

    def __bool__(self) -> bool:
        return self.signum is not None

    def _handle(self, signum, frame):
        self.signum = signum
        self._restore()  # the next signal does what it did before: a way out of a hung loop

    def _restore(self):
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}

    def __enter__(self):
        # Python delivers signals to the main thread only; elsewhere (a node's worker thread,
        # a test runner's thread) the flag simply never sets.
        if threading.current_thread() is threading.main_thread():
            for signum in STOP_SIGNALS:
                # None: a handler installed outside Python (rclpy's C handler), which could not
                # be put back; such a signal is left alone.
                if signal.getsignal(signum) is not None:
                    self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc):
        self._restore()
        return False
