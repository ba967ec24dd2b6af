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


def on_threads(threads: int | None) -> None:
    """Run this thread's torch ops on ``threads`` threads (None: leave them): a job on the second
    core's thread (:func:`mirror_thread`) takes its caller's count, so that its sums, and so its
    values, are those of the same work done in line."""
    if threads is not None:
        import torch

        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)


MIRROR_THREAD_ENV = "LVS_MIRROR_THREAD"
"""``0``: run a servo step's work on one thread: the two passes of a mirrored estimate
(``RUN@mirror``) and their regressor reads one after the other, and the clearance check
(``@safe``) after them. By default the flipped side and the check run on a second thread wherever
the process may use two cores."""
_MIRROR_POOL: dict = {}  # pid -> the pool: a forked child makes its own (the parent's thread is not in it)


def mirror_thread():
    """The process's one worker thread for a servo step's second core: the flipped side of a
    mirrored estimate (``lvs.estimator.Estimator.estimate_pair``) and the clearance check
    (``train.safe.SafeController``), or None where there is no second core for it (or
    ``LVS_MIRROR_THREAD=0``). Each job sets the thread's torch threads to its caller's (one, in a
    servo loop: ``use_servo_threads``), so its values are those of the same work done in line."""
    import os

    if os.environ.get(MIRROR_THREAD_ENV, "") == "0" or len(os.sched_getaffinity(0)) < 2:
        return None
    pid = os.getpid()
    if pid not in _MIRROR_POOL:
        from concurrent.futures import ThreadPoolExecutor

        _MIRROR_POOL.clear()
        _MIRROR_POOL[pid] = ThreadPoolExecutor(1, thread_name_prefix="lvs-mirror")
    return _MIRROR_POOL[pid]


COMPILE_ENV = "LVS_COMPILE"
"""Set to 1 (``lvs eval --compile`` does, for its workers too) and the servo's networks made after
(the learned estimator, the pose regressor, the clearance check) run through ``torch.compile``."""


def compile_default() -> bool:
    """Whether servo networks compile when not told (the ``LVS_COMPILE`` environment variable)."""
    import os

    return os.environ.get(COMPILE_ENV, "") == "1"


def _cloned(x):
    """Copies of the tensors in ``x`` (nested tuples and lists kept), made in the caller's mode."""
    return type(x)(_cloned(v) for v in x) if isinstance(x, (tuple, list)) else x.clone()


def compiled(fn, *example, what: str):
    """``fn`` (a module or a method) through ``torch.compile`` (TorchInductor: its small batch-1 ops
    fused into C++ kernels), compiled now on ``example`` so that the cost (seconds to a minute, less
    once TorchInductor's on-disk cache holds the kernels) is paid here and not in an episode. Its
    outputs equal eager ones up to float rounding. A UserError if it cannot compile. Both ways a
    servo step calls it are compiled here, so none compiles during a step, where another thread of
    the step may be running a network (a compile then breaks it).

    The graph's wrapper, which calls the kernels, is C++ too (TorchInductor's ``cpp_wrapper``): the
    same kernels, so the same values bit for bit, but no Python between them, so two threads of
    one servo step (``mirror_thread``) do not wait on each other for Python's lock. On this 2-core
    CPU two estimator passes on two threads took 12.3 and 15.4 ms each with the Python wrapper and
    11.5 and 11.5 ms with this one (one pass alone: 10.6-11.1 ms).

    The weights are frozen into the graph (TorchInductor's ``freezing``): constants, so its
    convolutions run prepacked through oneDNN. Unfrozen, PyTorch runs a batch-1 3x3 convolution
    of under 20,480 input values through its slow im2col path, which is every convolution of the
    pose regressor and two of the estimator's backbone (README, Benchmarks: the regressors' batch-1
    read took half the time frozen). Each network is compiled for its own instance, so two
    estimators in one process keep their own weights; a network whose weights change after this
    call must be compiled again (the servo's never change)."""
    import torch

    from lvs.errors import UserError

    import torch._dynamo

    # TorchDynamo keeps 8 graphs per function by default, over every instance: a process with several
    # estimators (lvs benchmark, an ensemble across estimators, lvs eval's methods) would otherwise
    # fall back to eager, silently slow, from the fifth estimator on (two graphs each, below)
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    import torch._inductor.config

    fast = torch.compile(fn, dynamic=False, options={"cpp_wrapper": True})
    # freezing as torch.compile's option is not applied (torch 2.11: the batch-1 regressors ran as slow
    # as unfrozen); as TorchInductor's config while these calls compile the graphs, it is
    try:  # a servo step calls it in one of two ways, each its own compiled graph (TorchDynamo guards on them)
        with torch._inductor.config.patch(freezing=True), torch.no_grad():
            fast(*example)  # normal tensors without grad: the pose regressor, the clearance check
        with torch._inductor.config.patch(freezing=True), torch.inference_mode():
            fast(*_cloned(example))  # tensors made in inference mode: the estimator's
    except Exception as e:  # no C++ compiler, an unsupported platform
        raise UserError(f"torch.compile of {what} failed ({type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''}); "
                        f"run without --compile (unset {COMPILE_ENV}), or install a C++ compiler for TorchInductor") from None
    return fast


CORE_SHARE_ENV = "LVS_CORE_SHARE"  # a folder of lock files, one per running job (lvs reproduce's OUT/.steps)


def held_locks(folder) -> set[str]:
    """The ``*.lock`` files in ``folder`` that some process holds an ``flock`` on now (Linux's
    ``/proc/locks``, read without touching the locks: probing one by taking it could make another
    process think that job is running). Empty where ``/proc/locks`` cannot be read."""
    import os
    from pathlib import Path

    try:
        lines = Path("/proc/locks").read_text().splitlines()
    except OSError:  # pragma: no cover - not Linux
        return set()
    held = set()
    for line in lines:
        parts = line.split()
        if len(parts) > 5 and parts[1] == "FLOCK" and parts[0][-1] == ":":  # skip '->' waiters
            maj, mnr, ino = parts[5].split(":")
            held.add((int(maj, 16), int(mnr, 16), int(ino)))
    out = set()
    for p in Path(folder).glob("*.lock"):
        try:
            st = p.stat()
        except OSError:
            continue
        if (os.major(st.st_dev), os.minor(st.st_dev), st.st_ino) in held:
            out.add(p.stem)
    return out


def cores_per_job(jobs: int) -> int:
    """This machine's cores divided among ``jobs`` running jobs (at least one each)."""
    import os

    return max(1, (os.cpu_count() or 1) // max(1, jobs))


def share_cores() -> int | None:
    """Set torch's thread count to this machine's cores divided among the jobs running now (the
    held locks in ``$LVS_CORE_SHARE``, this one's included) and return it; None (nothing changed)
    when the variable is unset. Training loops call it now and then, so a job that started alone
    with every core gives one back when a second starts beside it, and takes it again when that
    one ends: two 2-thread DQN learners on 2 cores ran 4.6x slower per update than two 1-thread
    ones (1,130 against 245 ms)."""
    import os

    folder = os.environ.get(CORE_SHARE_ENV)
    if not folder:
        return None
    import torch

    n = cores_per_job(len(held_locks(folder)))
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


def bf16_native() -> bool:
    """Whether this CPU computes bfloat16 in hardware (AMX or AVX-512 BF16, from Linux's
    ``/proc/cpuinfo``). Autocast to bfloat16 pays off there; elsewhere it is emulated: on an AVX2
    EPYC a DQN update at 128x128 took 3.35 s with it against 0.46 s in float32."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags
