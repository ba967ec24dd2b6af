"""Process helpers shared by the multi-process jobs (datagen workers, the finetune env worker)."""

from __future__ import annotations


def die_with_parent() -> None:
    """Linux: a worker gets SIGKILL when the parent dies, so a killed run leaves no orphans."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:  # pragma: no cover - not Linux
        pass


SERVO_THREADS = 1  # torch threads of a closed-loop servo process


def use_servo_threads() -> int:
    """One torch thread for batch-1 closed-loop inference (the estimator and the policy once per
    step). Under ``OMP_WAIT_POLICY=PASSIVE`` (the ``lvs`` CLI's) waking a second thread for each
    small op costs more than it saves: estimator + policy took 14.0 ms per step on one thread and
    31.9 ms on two, on this 2-core CPU (with spinning threads 14.8 and 12.5 ms, but those take the
    second core from everything else). Returns the count before, for the caller to restore."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(SERVO_THREADS)
    return before
