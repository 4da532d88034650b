"""Offline work on a real dask cluster that loses a worker mid-run: ``dask scheduler`` and two ``dask worker``
processes on loopback; while jobs run, a busy worker is killed (SIGKILL). The results must be complete, each
written once, and equal to a one-process run: the grasp database byte for byte, a calibration sweep row for
row (apart from its timings).
"""

from __future__ import annotations

import json

import pytest
from dask_cluster import BusyWorkerKiller, local_cluster


def _without_timings(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.endswith("_s")}


@pytest.mark.slow  # three models planned twice (about 30 s each way on two cores)
def test_db_build_survives_a_killed_worker_and_matches_a_one_process_build(tmp_path, monkeypatch):
    from drake_grasp.planning import grasp_database

    models = ["box_gelatin", "can_pet_food", "can_tuna"]  # among the quickest models with grasps
    here = grasp_database.build_database(models, workers=1, progress=False, out_dir=tmp_path / "here", force=True)
    assert sorted(here["built"]) == models

    writes = []
    atomic_write = grasp_database._atomic_write

    def counting_write(path, data):
        writes.append(path.name)
        atomic_write(path, data)

    monkeypatch.setattr(grasp_database, "_atomic_write", counting_write)
    with local_cluster(tmp_path) as (address, workers):
        killer = BusyWorkerKiller(address, workers)
        killer.start()
        remote = grasp_database.build_database(models, scheduler=address, progress=False,
                                               out_dir=tmp_path / "remote", force=True)
        killer.join(timeout=180)
    assert killer.killed is not None, "no worker was ever seen running a model"
    assert workers[killer.killed].returncode is not None  # it is dead, and the build still completed
    assert sorted(remote["built"]) == models
    for name in models:  # nothing lost, nothing written twice, the same bytes
        assert writes.count(f"{name}.npz") == 1, writes
        assert (tmp_path / "remote" / f"{name}.npz").read_bytes() == (tmp_path / "here" / f"{name}.npz").read_bytes()
    manifests = [json.loads((tmp_path / d / grasp_database.MANIFEST).read_text()) for d in ("here", "remote")]
    assert manifests[0] == manifests[1]
    assert all(r["up_to_date"] for r in grasp_database.database_status(models, out_dir=tmp_path / "remote"))


@pytest.mark.slow  # a few rendered clouds recognised twice
def test_a_calibration_sweep_survives_a_killed_worker_and_matches_a_one_process_sweep(tmp_path):
    from drake_grasp.calibration import recognition
    from drake_grasp.jobs import read_results

    jobs = recognition.make_jobs(["bowl_dip", "can_pet_food"], 3, seed=1)
    here = recognition.run_jobs(jobs, tmp_path / "here.jsonl", progress=False)
    with local_cluster(tmp_path) as (address, workers):
        killer = BusyWorkerKiller(address, workers)
        killer.start()
        remote = recognition.run_jobs(jobs, tmp_path / "remote.jsonl", scheduler=address, progress=False)
        killer.join(timeout=180)
    assert killer.killed is not None, "no worker was ever seen running a cloud"
    assert workers[killer.killed].returncode is not None
    assert [r["key"] for r in remote] == [j.key for j in jobs]
    lines = [json.loads(line) for line in (tmp_path / "remote.jsonl").read_text().splitlines() if line.strip()]
    assert sorted(r["key"] for r in lines) == sorted(j.key for j in jobs)  # each result saved exactly once
    assert sorted(read_results(tmp_path / "remote.jsonl")) == sorted(j.key for j in jobs)
    assert [_without_timings(r) for r in remote] == [_without_timings(r) for r in here]
