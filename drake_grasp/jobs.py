"""One resumable job runner for every sweep (calibrations, evaluations, the grasp database).

:func:`run_jobs` calls ``function(job, **kwargs)`` for each job and returns the results **in the order
of the jobs**, whatever order they finished in and however many workers ran them.

* **Keys and resumption.** Every job has a stable string key (``key(job)``, by default ``job.key``).
  With a ``results_path``, each finished job's result (a JSON object) is appended to that file as one
  JSON line (one ``write`` on a file opened for appending, so a line is whole or, after a crash, a
  fragment that is skipped on reading) holding the key under ``key_field``. A rerun reads the file
  first and runs only the jobs whose key is missing: an interrupted run resumes where it stopped, and a
  finished one costs nothing. Results are returned as they read back from the file, so a fresh run and
  a resumed one give equal results. Without a ``results_path`` nothing is saved or reused (the caller
  keeps its own record, e.g. with ``on_result``) and results need not be JSON.
* **Workers.** ``workers <= 1``: the jobs run one after the other in this process, without dask.
  ``workers > 1``: a ``dask.distributed.LocalCluster`` of that many single-threaded worker processes
  (at most one per job to run) is started for the run and closed after it. ``scheduler="tcp://HOST:PORT"``:
  the jobs go to that running dask scheduler's workers instead and ``workers`` is ignored; the scheduler
  and its workers need this package (and whatever ``function`` imports): the scheduler unpickles the tasks. If a worker dies, dask reruns its jobs on the
  others.
* **Failures.** A job that raises is *not* saved: the other jobs still run and are saved, then
  :class:`JobError` is raised naming every failed key with its exception (the first one is chained as
  ``__cause__``, with its traceback). A rerun therefore retries exactly the failed jobs. Failures are
  not recorded as rows because a rerun would then reuse them like results, and many failures are
  passing (a killed worker, a full disk); an outcome that *is* a result (a simulation that diverged)
  belongs in the row the job function returns. A ``KeyboardInterrupt`` stops the run at once; what
  finished before it is saved.
"""

from __future__ import annotations

import functools
import json
import os
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence


class JobError(RuntimeError):
    """Some jobs raised; the others ran to the end (and were saved).

    Attributes
    ----------
    failures : dict
        Key of each failed job -> the exception it raised, in job order.
    results : dict
        Key -> result of every job that did finish (saved ones included).
    """

    def __init__(self, failures: dict[str, BaseException], results: dict[str, Any], n_jobs: int,
                 results_path: Path | None):
        self.failures = failures
        self.results = results
        saved = f"; the {len(results)} others are saved in {results_path}" if results_path else ""
        lines = "\n".join(f"  job {key!r}: {type(exc).__name__}: {exc}" for key, exc in failures.items())
        super().__init__(f"{len(failures)} of {n_jobs} jobs failed{saved} (a rerun retries only the failed "
                         f"ones):\n{lines}")


def job_key(job: Any) -> str:
    """The default key of a job: its ``key`` attribute."""
    return job.key


def read_results(path: Path | str, *, key_field: str = "key",
                 reuse: Callable[[dict], bool] | None = None) -> dict[str, dict]:
    """The results saved in a results file, by key.

    Parameters
    ----------
    path : JSON-lines file (missing: no results).
    key_field : member of each row holding its key.
    reuse : rows for which it returns False are ignored (e.g. rows of an older format).

    Returns
    -------
    dict
        Key -> row, in file order; a key saved twice keeps its last row. Lines that do not parse (cut
        short by an interrupted run) or hold no key are skipped.
    """
    rows: dict[str, dict] = {}
    path = Path(path)
    if not path.is_file():
        return rows
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and isinstance(row.get(key_field), str) and (reuse is None or reuse(row)):
            rows[row[key_field]] = row
    return rows


def run_jobs(function: Callable[..., Any], jobs: Sequence[Any], results_path: Path | str | None = None, *,
             key: Callable[[Any], str] = job_key, kwargs: Mapping[str, Any] | None = None,
             key_field: str = "key", reuse: Callable[[dict], bool] | None = None,
             on_result: Callable[[str, Any], None] | None = None, workers: int = 1,
             scheduler: str | None = None, progress: bool = True, desc: str = "jobs") -> list[Any]:
    """Run ``function(job, **kwargs)`` for every job not yet in ``results_path``; the results in job order.

    Parameters
    ----------
    function : the work of one job; module-level (picklable) when dask runs it. With a
        ``results_path`` it returns a JSON-ready dict (the runner adds ``key_field`` if missing).
    jobs : picklable job descriptions, sent to ``function`` one at a time.
    results_path : JSON-lines file of finished jobs, read first (resume) and appended to as jobs finish;
        None: nothing is saved or reused.
    key : the stable, unique string key of a job.
    kwargs : keyword arguments passed to every call of ``function``.
    key_field : member of a saved row holding its key.
    reuse : saved rows for which it returns False are run again (e.g. an older row version).
    on_result : called here as ``on_result(key, result)`` when a job has finished and been saved, in
        completion order (not for reused results). Its exceptions stop the run.
    workers : local worker processes: <= 1 runs here without dask, > 1 a dask ``LocalCluster``.
    scheduler : address (``tcp://HOST:PORT``) of a running dask scheduler to use instead; ``workers`` is
        then ignored.
    progress : show a tqdm progress bar.
    desc : the bar's description.

    Returns
    -------
    list
        One result per job, in the order of ``jobs``.

    Raises
    ------
    ValueError, TypeError
        If two jobs share a key or a key is not a string (before anything runs).
    JobError
        After all the other jobs have finished and been saved, if some jobs raised.
    """
    from tqdm import tqdm

    keys = [key(job) for job in jobs]
    bad = [k for k in keys if not isinstance(k, str)]
    if bad:
        raise TypeError(f"job keys must be strings, got {bad[0]!r} ({type(bad[0]).__name__})")
    twice = sorted(k for k, n in Counter(keys).items() if n > 1)
    if twice:
        raise ValueError(f"{len(twice)} job keys are not unique: {', '.join(map(repr, twice[:5]))}"
                         + (", ..." if len(twice) > 5 else ""))
    kwargs = dict(kwargs or {})
    path = None if results_path is None else Path(results_path)
    results: dict[str, Any] = {}
    if path is not None:
        saved = read_results(path, key_field=key_field, reuse=reuse)
        results = {k: saved[k] for k in keys if k in saved}
    todo = [(k, job) for k, job in zip(keys, jobs) if k not in results]
    failures: dict[str, BaseException] = {}
    with tqdm(total=len(keys), initial=len(results), desc=desc, unit="job", disable=not progress) as bar, \
            _Appender(path) as out:
        if scheduler is None and workers <= 1:
            finished = _run_here(function, todo, kwargs)
        else:
            finished = _run_on_dask(function, todo, kwargs, workers, scheduler)
        try:
            for k, result, error in finished:
                if error is None and path is not None:
                    try:
                        result = out.append(_row(result, k, key_field))
                    except (TypeError, ValueError) as exc:  # not a JSON-ready dict: this job failed
                        error = exc
                if error is None:
                    results[k] = result
                    if on_result is not None:
                        on_result(k, result)
                else:
                    failures[k] = error
                bar.update(1)
                bar.set_postfix_str(f"{k}" + (f", {len(failures)} failed" if failures else ""))
        finally:
            finished.close()  # a stopped run closes its dask client and cluster here
    if failures:
        order = {k: i for i, k in enumerate(keys)}
        failures = dict(sorted(failures.items(), key=lambda item: order[item[0]]))
        raise JobError(failures, results, len(keys), path) from next(iter(failures.values()))
    return [results[k] for k in keys]


# ---------------------------------------------------------------------------------------------------
# Helpers


def _row(result: Any, key: str, key_field: str) -> dict:
    if not isinstance(result, dict):
        raise TypeError(f"a job with a results file must return a dict, got {type(result).__name__}")
    if key_field not in result:
        return {key_field: key, **result}
    if result[key_field] != key:
        raise ValueError(f"the job returned a row keyed {result[key_field]!r}")
    return result


class _Appender:
    """Appends whole JSON lines to a results file (nothing without a path)."""

    def __init__(self, path: Path | None):
        self.path = path
        self.fd: int | None = None

    def __enter__(self) -> "_Appender":
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            if os.fstat(self.fd).st_size:
                with open(self.path, "rb") as f:
                    f.seek(-1, os.SEEK_END)
                    if f.read(1) != b"\n":  # a line cut short by an interrupted run: end it
                        self._write(b"\n")
        return self

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def append(self, row: dict) -> dict:
        """Write ``row`` as one line; returns it as it reads back."""
        line = json.dumps(row)
        self._write((line + "\n").encode())
        return json.loads(line)

    def _write(self, data: bytes) -> None:
        while data:  # one write() on an O_APPEND file; the loop only matters for a short write
            data = data[os.write(self.fd, data):]


def _run_here(function: Callable, todo: Iterable[tuple[str, Any]],
              kwargs: dict) -> Iterator[tuple[str, Any, BaseException | None]]:
    """(key, result, None) or (key, None, exception) per job, run one after the other in this process."""
    for k, job in todo:
        try:
            result = function(job, **kwargs)
        except Exception as exc:
            yield k, None, exc
        else:
            yield k, result, None


def _run_on_dask(function: Callable, todo: Sequence[tuple[str, Any]], kwargs: dict, workers: int,
                 scheduler: str | None) -> Iterator[tuple[str, Any, BaseException | None]]:
    """As :func:`_run_here`, in completion order, on a local cluster or on ``scheduler``'s workers."""
    if not todo:
        return
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=min(workers, len(todo)), threads_per_worker=1, processes=True,
                               dashboard_address=None)
    try:
        with Client(scheduler or cluster, set_as_default=False) as client:
            if cluster is not None:
                client.wait_for_workers(len(cluster.workers))  # every worker takes a job from the start
            call = functools.partial(function, **kwargs)  # kwargs never clash with submit's own
            futures = {client.submit(call, job, pure=False): k for k, job in todo}
            for future in as_completed(futures, loop=client.loop):
                k = futures.pop(future)
                try:
                    result = future.result()
                except Exception as exc:
                    yield k, None, exc
                else:
                    yield k, result, None
    finally:
        if cluster is not None:
            cluster.close()
