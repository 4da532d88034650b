"""A real dask cluster on loopback for the tests: ``dask scheduler`` and ``dask worker`` processes."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def start_process(args: list[str], log: Path, env: dict | None = None) -> subprocess.Popen:
    with open(log, "w") as out:
        return subprocess.Popen([sys.executable, "-m", *args], stdout=out, stderr=subprocess.STDOUT, env=env)


def scheduler_address(path: Path) -> str:
    """The address in the scheduler's file, once it is written (it appears empty first)."""
    deadline = time.monotonic() + 60.0
    while True:
        try:
            return json.loads(path.read_text())["address"]
        except (FileNotFoundError, ValueError, KeyError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.01)


@contextlib.contextmanager
def local_cluster(folder: Path, n_workers: int = 2):
    """Yield ``(address, workers)``: a scheduler on 127.0.0.1 and ``n_workers`` single-threaded worker
    processes without nannies (so that killing one kills it for good), named ``w0``, ``w1``, ..."""
    from dask.distributed import Client

    # The scheduler and the workers unpickle test functions too: they import the tests' modules.
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH")) if p)}
    scheduler_file = folder / "scheduler.json"
    procs = [start_process(["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
                            "--no-dashboard", "--scheduler-file", str(scheduler_file)], folder / "scheduler.log", env)]
    try:
        address = scheduler_address(scheduler_file)
        workers = {f"w{i}": start_process(["distributed.cli.dask_worker", address, "--nthreads", "1", "--no-nanny",
                                           "--no-dashboard", "--name", f"w{i}"], folder / f"worker{i}.log", env)
                   for i in range(n_workers)}
        procs += workers.values()
        with Client(address, set_as_default=False) as client:
            client.wait_for_workers(n_workers, timeout=60)
        yield address, workers
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=60)


def _executing(dask_worker) -> list:
    """Run on a worker: the keys of the tasks it is executing."""
    return sorted(str(ts.key) for ts in dask_worker.state.executing)


class BusyWorkerKiller(threading.Thread):
    """In the background, wait until some worker is running a task, then SIGKILL that worker.

    After ``join()``: ``killed`` is the worker's name and ``task`` the dask key it was running (None if
    no worker was ever busy before ``timeout``).
    """

    def __init__(self, address: str, workers: dict[str, subprocess.Popen], timeout: float = 120.0):
        super().__init__(daemon=True)
        self.address, self.workers, self.timeout = address, workers, timeout
        self.killed: str | None = None
        self.task = None

    def run(self) -> None:
        from dask.distributed import Client

        with Client(self.address, set_as_default=False) as client:
            deadline = time.monotonic() + self.timeout
            while time.monotonic() < deadline:
                # Tasks a worker is executing now (not merely assigned to it, which the scheduler's
                # processing() would also list).
                busy = {w: keys for w, keys in client.run(_executing).items() if keys}
                if busy:
                    worker, keys = sorted(busy.items())[0]
                    name = client.scheduler_info()["workers"][worker]["name"]
                    victim = self.workers[name]
                    victim.send_signal(signal.SIGKILL)
                    victim.wait(timeout=60)
                    self.killed, self.task = name, keys[0]
                    return
                time.sleep(0.05)
