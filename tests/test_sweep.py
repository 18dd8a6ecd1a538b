"""Load sweeps: cases, a local process pool and a Dask LocalCluster agree, failures are
reported without losing other results, reruns skip finished cases, the slope fit is right."""

import json
import math

import numpy as np
import pytest
import tomli_w

from conftest import make_scene
from tpd_taichi import sweep
from tpd_taichi.cli import main

SCENE = make_scene({
    "particles.generate.nx": 8, "particles.generate.ny": 4,
    "walls.top": {"mechanics": "piston", "load_N": 5.0, "max_speed": 0.02},
    "stages": [{"kind": "pack", "max_time": 0.05, "damping": 300.0},
               {"kind": "load", "max_time": 0.05, "damping": 300.0},
               {"kind": "heat", "mechanics": "frozen", "duration": 3000.0, "frames": 4}]})
SETS = {"walls.top.load_N": [5.0, 50.0]}


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("sweep") / "s.toml"
    p.write_text(tomli_w.dumps(SCENE))
    return p


def test_slope_fit_recovers_a_power_law():
    F = np.array([1.0, 3.0, 10.0, 30.0, 100.0])
    k = 0.05 * F ** 0.37 * (1 + np.array([1e-3, -1e-3, 2e-3, 0.0, -2e-3]))
    s = sweep.load_slope(F, k)
    assert s["slope"] == pytest.approx(0.37, abs=2e-3)
    assert s["ci"][0] < 0.37 < s["ci"][1] and s["ci"][1] - s["ci"][0] < 0.02


def test_cases_and_set_parsing():
    sets = sweep.parse_set(["walls.top.load_kg=1,3,10", "particles.radius_spread=0.01"])
    assert sets == {"walls.top.load_kg": [1, 3, 10], "particles.radius_spread": [0.01]}
    cs = sweep.cases(sets, seeds=2)
    assert len(cs) == 6 and len({c["id"] for c in cs}) == 6
    assert cs[0]["overrides"] == {"walls.top.load_kg": 1, "particles.radius_spread": 0.01,
                                  "seed": 0}


def test_local_sweep_failure_resume_and_cluster_agree(scene_file, tmp_path):
    out = tmp_path / "local"
    bad = {"walls.top.load_N": [5.0, 50.0, -1.0]}          # -1 N: an invalid case
    res = sweep.run_sweep(scene_file, bad, 1, out, workers=2)
    assert len(res["results"]) == 2 and len(res["failed"]) == 1
    assert "walls.top.load_N" in res["failed"][0]["error"]
    assert (out / res["failed"][0]["id"] / "error.txt").exists()
    k = {r["id"]: r["k_eff"] for r in res["results"]}
    assert all(v > 0 for v in k.values())
    assert res["slope"] is not None and 0.2 < res["slope"]["slope"] < 0.6
    again = sweep.run_sweep(scene_file, SETS, 1, out, workers=2)   # resumes: nothing to run
    assert sorted(again["skipped"]) == sorted(k) and not again["failed"]
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        res2 = sweep.run_sweep(scene_file, SETS, 1, tmp_path / "dask",
                               scheduler=cluster.scheduler_address)
    k2 = {r["id"]: r["k_eff"] for r in res2["results"]}
    assert k2.keys() == k.keys()
    for key in k:
        assert k2[key] == pytest.approx(k[key], rel=1e-12)        # deterministic engine


def test_cli_sweep_rejects_a_bad_value_before_running(scene_file, tmp_path, capsys):
    assert main(["sweep", str(scene_file), "--set", "walls.top.load_N=5,-1",
                 "-o", str(tmp_path)]) == 2
    assert "walls.top.load_N" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
