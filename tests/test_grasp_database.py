"""The grasp database build: determinism across schedulers, resume, status, relabelling."""

import hashlib
import json

import numpy as np
import pytest

from drake_grasp.planning import grasp_database as gdb
from drake_grasp.core import GraspSet
from drake_grasp.curves import GraspCalibration
from drake_grasp.planning.offline import PlannerParams

#: Small sets so the test stays fast; determinism does not depend on the size.
SMALL = PlannerParams(n_surface=60, n_robust=60, n_refine=15, refine_rounds=1, refine_proposals=1,
                      min_grasps=10, max_grasps=40, max_rounds=1)
MODELS = ["can_tuna", "mug_small"]


def digests(folder):
    # The build's products; timings vary run to run and .lock is the manifest's lock file.
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())
            if p.name != gdb.TIMINGS and p.name != ".lock"}


def test_two_worker_cluster_is_byte_identical_to_one_process(tmp_path):
    serial, cluster = tmp_path / "serial", tmp_path / "cluster"
    gdb.build_database(MODELS, workers=0, params=SMALL, out_dir=serial, progress=False)
    gdb.build_database(MODELS, workers=2, params=SMALL, out_dir=cluster, progress=False)
    a, b = digests(serial), digests(cluster)
    assert sorted(a) == ["can_tuna.npz", "manifest.json", "mug_small.npz"]
    assert a == b  # the npz files and the manifest, byte for byte
    # Each file is a valid GraspSet file with the extra columns.
    for name in MODELS:
        grasps = GraspSet.load(serial / f"{name}.npz")
        assert len(grasps) > 0 and set(grasps.source) == {name}
        with np.load(serial / f"{name}.npz") as z:
            assert z["quality_perturbed"].shape == (len(grasps), 7)
            assert z["X"].dtype == np.float32


def test_resume_status_and_relabel(tmp_path):
    out = tmp_path / "db"
    first = gdb.build_database(MODELS[:1], workers=0, params=SMALL, out_dir=out, progress=False)
    assert first["built"] == MODELS[:1]
    status = gdb.database_status(MODELS, out_dir=out, params=SMALL)
    assert [(r["model"], r["up_to_date"], r["needs"]) for r in status] == [
        ("can_tuna", True, ""), ("mug_small", False, "plan")]
    assert status[0]["grasps"] > 0 and status[0]["config_hash"] == status[0]["built_hash"]
    # Resume: only the missing model is planned.
    again = gdb.build_database(MODELS, workers=0, params=SMALL, out_dir=out, progress=False)
    assert again["built"] == ["mug_small"] and again["skipped"] == ["can_tuna"]
    # A different planner configuration makes everything stale.
    other = PlannerParams(**{**SMALL.__dict__, "max_grasps": 30})
    assert not any(r["up_to_date"] for r in gdb.database_status(MODELS, out_dir=out, params=other))
    # A new calibration relabels (confidences only) without replanning.
    before = gdb.load_model_grasps("can_tuna", out)
    cal = GraspCalibration(0.5, 0.02, 0.01, "test")
    assert gdb.database_status(MODELS, out_dir=out, params=SMALL, calibration=cal)[0]["needs"] == "relabel"
    result = gdb.build_database(MODELS, workers=0, params=SMALL, out_dir=out, progress=False, calibration=cal)
    assert result["relabelled"] == MODELS and result["built"] == []
    after = gdb.load_model_grasps("can_tuna", out)
    np.testing.assert_array_equal(before.X_OG, after.X_OG)
    np.testing.assert_array_equal(before.quality_perturbed, after.quality_perturbed)
    expected = cal.probability(after.quality_perturbed) @ np.array([3, 1, 1, 1, 1, 1, 1]) / 9
    np.testing.assert_allclose(after.confidence, expected, atol=1e-6)
    manifest = json.loads((out / gdb.MANIFEST).read_text())
    assert manifest["calibration"]["digest"] == cal.digest()
    assert all(r["up_to_date"] for r in gdb.database_status(MODELS, out_dir=out, params=SMALL, calibration=cal))


def test_npz_bytes_are_deterministic():
    arrays = {"a": np.arange(5, dtype=np.float32), "s": np.array(["x", "yy"])}
    assert gdb.npz_bytes(arrays) == gdb.npz_bytes(dict(arrays))


def test_missing_model_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="db build --models can_soup"):
        gdb.load_model_grasps("can_soup", tmp_path)


@pytest.mark.slow  # one model with the default planner, ~15 s on an idle core
def test_rebuilding_a_committed_model_reproduces_its_file(tmp_path):
    """The committed database is generated data: `drake-grasp db build` remakes it.

    Byte for byte on the machine that built it; another BLAS or numpy build may move float32 values by
    a few ulps, so the test asks for the same grasps (counts, sources and widths exactly; poses, qualities
    and confidences within 1e-6: a confidence is the graded Fig. 5 curve of the qualities, so an ulp of
    quality can move it by an ulp) and the same manifest entry apart from the file's hash.
    """
    name = "can_soup"
    gdb.build_database([name], workers=0, out_dir=tmp_path, progress=False)
    committed = gdb.database_dir() / f"{name}.npz"
    with np.load(tmp_path / f"{name}.npz") as new, np.load(committed) as old:
        assert sorted(new.files) == sorted(old.files)
        for key in old.files:
            a, b = new[key], old[key]
            assert a.shape == b.shape and a.dtype == b.dtype, key
            if a.dtype.kind == "f" and key != "width":
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-6, err_msg=key)
            else:
                np.testing.assert_array_equal(a, b, err_msg=key)
    entry = json.loads((tmp_path / "manifest.json").read_text())["models"][name]
    entry_old = json.loads((gdb.database_dir() / "manifest.json").read_text())["models"][name]
    assert {k: v for k, v in entry.items() if k != "file_sha256"} == \
        {k: v for k, v in entry_old.items() if k != "file_sha256"}
