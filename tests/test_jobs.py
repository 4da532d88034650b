"""The resumable job runner (drake_grasp.jobs): resumption, order, dask workers, failures, bad arguments.

The dask tests are ordered by events, never by time: a job that has to finish after another waits for a
file that the test writes when that other job's result has arrived. The waits have a long safety
timeout so that a broken runner fails the test instead of hanging it.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from dask_cluster import scheduler_address as _scheduler_address
from dask_cluster import start_process as _start

from drake_grasp.jobs import JobError, read_results, run_jobs

TESTS = Path(__file__).resolve().parent


# ---------------------------------------------------------------------------------------------------
# Job functions (module level: dask workers import them from this file)


def key(job: int) -> str:
    return f"j{job}"


def square(job: int, *, log: str | None = None, fail: int | None = None) -> dict:
    """{"value": job**2}; each call appends the job to ``log``; job ``fail`` raises."""
    if log is not None:
        with open(log, "a") as f:
            f.write(f"{job}\n")
    if job == fail:
        raise ValueError(f"job {job} failed on purpose")
    return {"value": job * job}


def _wait_for(path: Path, what: str) -> None:
    deadline = time.monotonic() + 60.0  # a safety net against a hang, not part of the test
    while not path.exists():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} never happened")
        time.sleep(0.01)


def after_j1(job: int, *, gate: str | None = None) -> dict:
    """Job 0 waits until ``gate`` exists (the test writes it when job 1's result has arrived)."""
    if gate is not None and job == 0:
        _wait_for(Path(gate), "job 1's result")
    return {"value": job * job, "pid": os.getpid()}


def gated(job: int, *, folder: str) -> dict:
    """Marks its start (``started-JOB-PID``); every job but 0 then waits for ``folder/gate``."""
    (Path(folder) / f"started-{job}-{os.getpid()}").touch()
    if job != 0:
        _wait_for(Path(folder) / "gate", "the gate")
    return {"value": job * job, "pid": os.getpid()}


def ran(log: Path) -> list[int]:
    return [int(line) for line in log.read_text().split()] if log.exists() else []


def without_pid(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "pid"} for r in rows]


# ---------------------------------------------------------------------------------------------------
# In process


def test_an_interrupted_run_resumes_and_runs_only_the_missing_jobs(tmp_path):
    path, log = tmp_path / "rows.jsonl", tmp_path / "calls.log"
    jobs = list(range(6))

    def interrupted(job, **kw):
        if job == 3:
            raise KeyboardInterrupt  # Ctrl-C: stops the run at once
        return square(job, **kw)

    with pytest.raises(KeyboardInterrupt):
        run_jobs(interrupted, jobs, path, key=key, kwargs={"log": str(log)}, progress=False)
    assert ran(log) == [0, 1, 2]
    assert list(read_results(path)) == ["j0", "j1", "j2"]  # what finished is on disk
    with open(path, "a") as f:
        f.write('{"key": "j3", "val')  # a line cut short when the process died

    rows = run_jobs(square, jobs, path, key=key, kwargs={"log": str(log)}, progress=False)
    assert ran(log) == [0, 1, 2, 3, 4, 5]  # only the missing jobs ran
    assert rows == [{"key": f"j{i}", "value": i * i} for i in jobs]
    # The fragment was ended, not glued to the next row: every job's row reads back.
    lines = path.read_text().splitlines()
    assert lines[3] == '{"key": "j3", "val' and len(lines) == 7
    assert read_results(path) == {r["key"]: r for r in rows}

    again = run_jobs(square, jobs, path, key=key, kwargs={"log": str(log)}, progress=False)
    assert again == rows and len(ran(log)) == 6  # a finished sweep costs nothing


def pair(job: int) -> dict:
    return {"pair": (job, float(job) / 3)}


def test_a_fresh_run_returns_what_a_resumed_run_reads_back(tmp_path):
    fresh = run_jobs(pair, [1, 2], tmp_path / "rows.jsonl", key=key, progress=False)
    resumed = run_jobs(pair, [1, 2], tmp_path / "rows.jsonl", key=key, progress=False)
    assert fresh == resumed == [{"key": "j1", "pair": [1, 1 / 3]}, {"key": "j2", "pair": [2, 2 / 3]}]


def test_results_follow_the_jobs_not_the_file_or_completion_order(tmp_path):
    path, log = tmp_path / "rows.jsonl", tmp_path / "calls.log"
    # Saved rows in another order, one of an older format (reuse rejects it), one of another sweep.
    saved = [{"key": "j4", "value": -4}, {"key": "j1", "value": -1}, {"key": "j2", "value": -2, "v": 0},
             {"key": "other", "value": 0}]
    path.write_text("".join(json.dumps(r) + "\n" for r in saved))
    rows = run_jobs(square, list(range(6)), path, key=key, kwargs={"log": str(log)},
                    reuse=lambda r: r.get("v", 1) == 1, progress=False)
    assert [r["key"] for r in rows] == [f"j{i}" for i in range(6)]
    assert [r["value"] for r in rows] == [0, -1, 4, 9, -4, 25]  # j1, j4 reused; j2 (old format) rerun
    assert ran(log) == [0, 2, 3, 5]


def test_a_failing_job_is_reported_after_the_others_are_saved(tmp_path):
    path, log = tmp_path / "rows.jsonl", tmp_path / "calls.log"
    jobs = list(range(5))
    with pytest.raises(JobError) as info:
        run_jobs(square, jobs, path, key=key, kwargs={"log": str(log), "fail": 2}, progress=False)
    error = info.value
    assert list(error.failures) == ["j2"] and isinstance(error.failures["j2"], ValueError)
    assert error.__cause__ is error.failures["j2"]  # its traceback is kept
    assert "job 'j2': ValueError: job 2 failed on purpose" in str(error) and str(path) in str(error)
    assert ran(log) == [0, 1, 2, 3, 4]  # the jobs after the failure still ran ...
    assert sorted(read_results(path)) == sorted(error.results) == ["j0", "j1", "j3", "j4"]  # ... and are saved

    rows = run_jobs(square, jobs, path, key=key, kwargs={"log": str(log)}, progress=False)
    assert ran(log)[5:] == [2]  # the rerun retries only the failed job
    assert [r["value"] for r in rows] == [0, 1, 4, 9, 16]


def test_a_result_that_cannot_be_saved_is_a_failure_of_its_job(tmp_path):
    def bad(job):
        return {"key": "someone-else"} if job == 1 else ([job] if job == 2 else {"value": job})

    with pytest.raises(JobError) as info:
        run_jobs(bad, [0, 1, 2, 3], tmp_path / "rows.jsonl", key=key, progress=False)
    failures = info.value.failures
    assert list(failures) == ["j1", "j2"]
    assert isinstance(failures["j1"], ValueError) and "someone-else" in str(failures["j1"])
    assert isinstance(failures["j2"], TypeError) and "dict" in str(failures["j2"])
    assert sorted(read_results(tmp_path / "rows.jsonl")) == ["j0", "j3"]


def test_bad_arguments_are_refused_before_anything_runs(tmp_path):
    path, log = tmp_path / "rows.jsonl", tmp_path / "calls.log"
    with pytest.raises(ValueError, match=r"not unique: 'j1'"):
        run_jobs(square, [1, 2, 1], path, key=key, kwargs={"log": str(log)}, progress=False)
    with pytest.raises(TypeError, match="strings"):
        run_jobs(square, [1, 2], path, key=lambda job: job, kwargs={"log": str(log)}, progress=False)
    assert not log.exists() and not path.exists()


def test_without_a_results_file_results_are_handed_over_as_they_finish():
    seen = []
    rows = run_jobs(square, [3, 1, 2], key=key, on_result=lambda k, r: seen.append((k, r)), progress=False)
    assert rows == [{"value": 9}, {"value": 1}, {"value": 4}]  # no key added: nothing is saved
    assert seen == [("j3", {"value": 9}), ("j1", {"value": 1}), ("j2", {"value": 4})]


# ---------------------------------------------------------------------------------------------------
# Dask


def test_two_local_worker_processes_give_the_in_process_results_in_job_order(tmp_path):
    gate = tmp_path / "j1-received"
    jobs = list(range(4))
    finished = []

    def arrived(k, row):
        finished.append(k)
        if k == "j1":
            gate.touch()

    # j0 cannot finish before j1's result has arrived here, so j1 ran in a second process meanwhile.
    rows = run_jobs(after_j1, jobs, tmp_path / "cluster.jsonl", key=key, kwargs={"gate": str(gate)},
                    on_result=arrived, workers=2, progress=False)
    assert finished.index("j1") < finished.index("j0") and sorted(finished) == [key(j) for j in jobs]
    assert [r["key"] for r in rows] == [key(j) for j in jobs]  # job order, not completion order
    assert rows[0]["pid"] != rows[1]["pid"] and os.getpid() not in {r["pid"] for r in rows}

    here = run_jobs(after_j1, jobs, tmp_path / "here.jsonl", key=key, progress=False)
    assert {r["pid"] for r in here} == {os.getpid()}
    assert without_pid(rows) == without_pid(here)


def test_a_worker_killed_on_an_existing_scheduler_does_not_stop_the_run(tmp_path):
    """A real ``dask scheduler`` and two ``dask worker`` processes on localhost; after the first result one
    worker, busy with a job, is killed (SIGKILL): dask reruns its job on the other and the run completes."""
    from dask.distributed import Client

    scheduler_file = tmp_path / "scheduler.json"
    # The scheduler unpickles the tasks too: both import this test module.
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    procs = [_start(["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                     "--scheduler-file", str(scheduler_file)], tmp_path / "scheduler.log", env)]
    try:
        address = _scheduler_address(scheduler_file)
        assert address.startswith("tcp://127.0.0.1:")
        workers = [_start(["distributed.cli.dask_worker", address, "--nthreads", "1", "--no-nanny",
                           "--no-dashboard", "--name", f"w{i}"], tmp_path / f"worker{i}.log", env)
                   for i in range(2)]
        procs += workers
        with Client(address, set_as_default=False) as client:
            client.wait_for_workers(2, timeout=60)

        killed = {}

        def kill_a_busy_worker(k, row):
            if killed:
                return
            # A worker has started a gated job (job 1 or later) and is waiting: kill it, then open the gate.
            while not (busy := sorted(p for p in tmp_path.glob("started-*") if not p.name.startswith("started-0-"))):
                time.sleep(0.01)
            job, pid = (int(v) for v in busy[0].name.split("-")[1:])
            victim = next(w for w in workers if w.pid == pid)
            victim.send_signal(signal.SIGKILL)
            victim.wait(timeout=60)
            killed.update(job=job, pid=pid)
            (tmp_path / "gate").touch()

        jobs = list(range(6))
        rows = run_jobs(gated, jobs, tmp_path / "rows.jsonl", key=key, kwargs={"folder": str(tmp_path)},
                        on_result=kill_a_busy_worker, scheduler=address, progress=False)
        assert [r["key"] for r in rows] == [key(j) for j in jobs]
        assert [r["value"] for r in rows] == [j * j for j in jobs]
        survivor = next(w for w in workers if w.pid != killed["pid"]).pid
        assert {r["pid"] for r in rows[1:]} == {survivor}  # every gated job finished on the survivor,
        starts = {p.name for p in tmp_path.glob(f"started-{killed['job']}-*")}
        assert starts == {f"started-{killed['job']}-{killed['pid']}", f"started-{killed['job']}-{survivor}"}
        # ... the killed one after being started on the killed worker.

        # A job that raises on a remote worker: the others are saved, the error names it.
        with pytest.raises(JobError, match=r"job 'j1': ValueError: job 1 failed on purpose"):
            run_jobs(square, [0, 1, 2], tmp_path / "remote.jsonl", key=key, kwargs={"fail": 1}, scheduler=address,
                     progress=False)
        assert sorted(read_results(tmp_path / "remote.jsonl")) == ["j0", "j2"]
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=60)


# ---------------------------------------------------------------------------------------------------
# A call site


def test_the_grasp_calibration_reads_its_committed_executions_back_through_the_runner(tmp_path, monkeypatch):
    """The executions behind models/calibration/grasps.json, as a work file, are reused as they are
    (nothing is simulated) and give the committed rows and curve."""
    from drake_grasp import paths
    from drake_grasp.calibration import grasps as gc

    committed = json.loads((paths.models_dir() / "calibration" / "grasps.json").read_text())
    raw = committed["raw"]
    items = [{"id": r["id"], "model": r["model"], "index": r["index"], "quality": r["quality"],
              "robust_quality": r["robust_quality"], "X_OG": [], "width": 0.0} for r in raw]
    work = tmp_path / "work.jsonl"
    work.write_text("".join(json.dumps(r) + "\n" for r in reversed(raw)))  # finished in another order

    def no_simulation(item, params):
        raise AssertionError(f"{item['id']} was simulated again")

    monkeypatch.setattr(gc, "calibration_grasps", lambda models, n, n_bins, seed=0: items)
    monkeypatch.setattr(gc, "_execute", no_simulation)
    result = gc.run_grasp_calibration(n_grasps=len(raw), work_file=work, write=False, progress=False)
    assert result["raw"] == raw and result["models"] == committed["models"]
    assert result["n_grasps"] == committed["n_grasps"] and result["success_rate"] == committed["success_rate"]
    # The curve, not its parameters: with 98 % of the executions lifted the logistic's midpoint and scale
    # are poorly identified (the JSON's qualities, rounded to 1e-6, move the midpoint by 2 %), while the
    # probabilities it gives move by less than 1e-3.
    from drake_grasp.curves import GraspCalibration

    q = np.linspace(1e-6, max(r["quality"] for r in raw), 500)
    refit = GraspCalibration(**result["parameters"]).probability(q)
    np.testing.assert_allclose(refit, GraspCalibration(**committed["parameters"]).probability(q), rtol=0, atol=1e-3)
    # The stored band and flatness test come from the stored rows: the band (refits of resamples) is the
    # committed one exactly, the test (of the refitted curve) within the refit's movement.
    assert result["band95"] == committed["band95"]
    assert result["flatness"]["n"] == committed["flatness"]["n"]
    assert result["flatness"]["p_value"] == pytest.approx(committed["flatness"]["p_value"], abs=0.02)
