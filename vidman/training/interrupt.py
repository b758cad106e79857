"""Ctrl-C and SIGTERM during training: finish the step in progress and checkpoint it (``training.trainer``)."""

from __future__ import annotations

import signal
import sys
import threading

import torch


class DeferredInterrupt:
    """SIGINT and SIGTERM set a flag that the loop reads between steps (the step in progress
    completes and is checkpointed); a second SIGINT stops at once, saving nothing. SIGTERM never
    stops at once: torchrun sends it to the workers after the Ctrl-C they already got (and waits
    30 s before SIGKILL), and SLURM sends it before preempting. Only in the main thread."""

    def __init__(self) -> None:
        self.flag = False
        self._installed = False
        self._previous: dict = {}

    def __enter__(self) -> "DeferredInterrupt":
        if threading.current_thread() is threading.main_thread():
            self._previous = {signal.SIGINT: signal.signal(signal.SIGINT, self._handle),
                              signal.SIGTERM: signal.signal(signal.SIGTERM, self._handle_term)}
            self._installed = True
        return self

    def _handle(self, signum, frame) -> None:
        if self.flag:
            raise KeyboardInterrupt
        self.flag = True
        print("\ninterrupt: finishing the current step and checkpointing it (Ctrl-C again: stop now, unsaved)",
              file=sys.stderr, flush=True)

    def _handle_term(self, signum, frame) -> None:
        if not self.flag:
            print("\nSIGTERM: finishing the current step and checkpointing it", file=sys.stderr, flush=True)
        self.flag = True

    def requested(self, acc) -> bool:
        if acc.num_processes == 1:
            return self.flag
        flag = torch.tensor([float(self.flag)], device=acc.device)  # every rank stops at the same step
        return bool(acc.reduce(flag, reduction="sum").item() > 0)

    def __exit__(self, *exc) -> None:
        if self._installed:
            for sig, previous in self._previous.items():
                default = signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL
                signal.signal(sig, previous if previous is not None else default)
