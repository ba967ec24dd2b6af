"""Where the independent units of work run: in this machine's processes (``local``) or as Ray tasks.

``lvs datagen`` cuts its work into shards and ``lvs eval`` into chunks of one method's episodes;
with ``--backend ray`` each unit is a Ray task with one CPU, retried when its worker dies. Ray is
an optional extra (``uv sync --extra ray``), imported only here and by the callers' Ray paths.

- No ``--ray-address``: a local Ray instance with one CPU per worker is started and stopped.
- ``--ray-address HOST:PORT`` (or ``auto``): join a running cluster (``ray start --head`` on one
  node, ``ray start --address HOST:PORT`` on the others). Every node must see the output folder
  at the same path (a shared filesystem); a task on a node that does not see it fails with
  :class:`FolderNotShared`, which the driver reports instead of writing a partial result.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import time
import uuid
from pathlib import Path

from lvs.errors import UserError

# Under `uv run`, Ray would start every worker through `uv run` too, in a copy of the driver's
# working directory (uploaded as the job's working_dir), where uv builds a fresh environment: in
# CI (`uv run pytest` in the project) the workers never came up. lvs workers use the driver's
# environment as it is; this must be set before Ray is imported.
os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")

BACKENDS = ("local", "ray")
RAY_EXTRA = "uv sync --extra ray (or pip install 'lvs[ray]')"
CONNECT_TIMEOUT_S = 10.0
POLL_S = 0.5  # how often the driver takes the tasks' progress (each poll costs the driver CPU the workers could use)
TASK_RETRIES = 3  # a task whose worker process dies is run again, up to this many times


class FolderNotShared(RuntimeError):
    """A Ray task ran on a node that does not see the driver's output folder."""


def check_backend(backend: str, address: str | None) -> None:
    """Refuse an unknown backend, a missing Ray, or an unreachable cluster before any work is done."""
    if backend not in BACKENDS:
        raise UserError(f"unknown --backend {backend!r}; use local or ray")
    if address and backend != "ray":
        raise UserError("--ray-address needs --backend ray")
    if backend != "ray":
        return
    try:
        import ray  # noqa: F401
    except ImportError:
        raise UserError(f"--backend ray needs Ray, an optional extra: install it with {RAY_EXTRA}") from None
    if address and address != "auto":
        _check_reachable(address)


def _check_reachable(address: str) -> None:
    host, _, port = address.split("://", 1)[-1].rpartition(":")
    if not host or not port.isdigit():
        raise UserError(f"--ray-address {address!r}: give the head node as HOST:PORT (what `ray start --head` prints) or auto")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise UserError(f"--ray-address {address}: cannot reach a Ray head node there ({e.strerror or e}); "
                        f"start one with `ray start --head --port {port}` or fix the address") from None


@contextlib.contextmanager
def ray_session(address: str | None, num_cpus: int):
    """Connect to (or start) Ray for the duration; a session the caller already opened is reused."""
    import ray

    if ray.is_initialized():
        yield ray
        return
    kw = {"log_to_driver": False, "configure_logging": True, "logging_level": logging.WARNING}
    try:
        if address:
            ray.init(address=address, **kw)
        else:
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, **kw)  # never a cluster found on this machine
    except ConnectionError as e:
        raise UserError(f"--ray-address {address}: could not join the Ray cluster ({e}); check `ray status` on the head node") from None
    try:
        yield ray
    finally:
        ray.shutdown()


class Progress:
    """A Ray actor the tasks send per-episode progress to, without waiting: a task blocked in a call
    would hand its CPU back to Ray, which then starts another worker process beside it."""

    def __init__(self):
        self.items = []

    def add(self, items: list) -> None:
        self.items += items

    def take(self) -> list:
        items, self.items = self.items, []
        return items


class Reporter:
    """A task's side of :class:`Progress`: items are sent in batches, at most every ``every_s``
    seconds (and on :meth:`flush`), so a task makes a few actor calls, not one per episode."""

    def __init__(self, progress, every_s: float = 0.5):
        self.progress, self.every_s, self.items = progress, every_s, []
        self.last = time.monotonic()

    def __call__(self, *item) -> None:
        self.items.append(item)
        if time.monotonic() - self.last >= self.every_s:
            self.flush()

    def flush(self) -> None:
        if self.items:
            self.progress.add.remote(self.items)
            self.items = []
        self.last = time.monotonic()


def gather(refs: list, progress, report, folder: Path) -> list:
    """Wait for the Ray tasks ``refs``, passing every item they sent to ``progress`` (a
    :class:`Progress` actor) to ``report(*item)``; return their results in order. A task's error is
    raised after its retries (the other tasks are cancelled); :class:`FolderNotShared` becomes one
    clear error."""
    import ray

    left = list(refs)

    def drain():
        for item in ray.get(progress.take.remote()):
            report(*item)

    try:
        while left:
            ready, left = ray.wait(left, timeout=POLL_S)
            drain()
            ray.get(ready)
        drain()
        return ray.get(list(refs))
    except FolderNotShared:
        raise not_shared_error(folder) from None
    except BaseException:
        for ref in left:
            ray.cancel(ref, force=True)
        raise


def visibility_token(folder: Path) -> str:
    """Leave a fresh file in ``folder`` that every task checks for (see :func:`enter_task`); return
    its absolute path, with the driver's working directory, as the token the tasks get."""
    folder = Path(folder).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f".lvs-node-check-{uuid.uuid4().hex[:12]}"
    path.write_text("written by the lvs driver; its tasks check they see it\n")
    return f"{os.getcwd()}\n{path}"


def drop_token(token: str) -> None:
    Path(token.split("\n")[1]).unlink(missing_ok=True)


def enter_task(token: str) -> None:
    """In a task: work from the driver's working directory (relative paths mean the same there), and
    raise :class:`FolderNotShared` if this node does not see the driver's files."""
    cwd, path = token.split("\n")
    try:
        os.chdir(cwd)
    except OSError:
        pass
    if not Path(path).exists():
        raise FolderNotShared(f"{Path(path).parent} is not visible from node {socket.gethostname()} (pid {os.getpid()}); "
                              "put --out on a filesystem every Ray node mounts at the same path")


def not_shared_error(folder: Path) -> UserError:
    return UserError(f"{folder} is not visible from every Ray node: put --out on a filesystem all nodes mount at the "
                     "same path, then rerun the same command (finished units are kept)")
