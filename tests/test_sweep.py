"""Load sweeps: cases, the local runner and a Dask LocalCluster agree, failures (including a
worker process killed by a signal) are reported without losing other results, reruns skip
finished cases, pack-once beds load from their file, the slope fit is right."""

import json
import math
import os
import signal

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
KILLED = sweep.cases(SETS, 1, base_seed=SCENE["seed"])[0]["id"]   # the case whose worker dies
_CASE_PROCESS = sweep._case_process


def _worker_killed_at_start(scene_path, case, out_dir, opts):
    """A case's worker process that dies by SIGKILL as case KILLED starts, as the
    out-of-memory killer would kill it; the other cases run as usual. It runs in the spawned
    worker, which imports it from this module (the parent's monkeypatch does not reach there)."""
    if case["id"] == KILLED:
        os.kill(os.getpid(), signal.SIGKILL)
    _CASE_PROCESS(scene_path, case, out_dir, opts)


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
    # values read as in tpd run --set (TOML, else a string); a TOML array is the list
    assert sweep.parse_set(["contact.normal=line,hertz", "walls.top.load_kg=[1, 2.5]",
                            "output.velocities=true"]) == {
        "contact.normal": ["line", "hertz"], "walls.top.load_kg": [1, 2.5],
        "output.velocities": [True]}
    # seeds start at the scene's seed; a swept seed is not overridden
    assert [c["overrides"]["seed"] for c in sweep.cases({"a": [1]}, 3, base_seed=7)] == [7, 8, 9]
    assert [c["overrides"] for c in sweep.cases({"seed": [4, 5]}, 1, base_seed=7)] == \
        [{"seed": 4}, {"seed": 5}]
    with pytest.raises(ValueError, match="'seed' is also a swept key"):
        sweep.cases({"seed": [4, 5]}, 2)


def test_local_sweep_failure_resume_and_cluster_agree(scene_file, tmp_path):
    out = tmp_path / "local"
    bad = {"walls.top.load_N": [5.0, 50.0, -1.0]}          # -1 N: an invalid case
    res = sweep.run_sweep(scene_file, bad, 1, out, workers=2)
    assert len(res["results"]) == 2 and len(res["failed"]) == 1
    assert "walls.top.load_N" in res["failed"][0]["error"]
    assert (out / res["failed"][0]["id"] / "error.txt").exists()
    k = {r["id"]: r["k_eff"] for r in res["results"]}
    assert all(v > 0 for v in k.values())
    # the sweep keeps the scene's seed: a case is the same run as `tpd run` at that load
    import tpd_taichi as tp
    from tpd_taichi.analysis import fit_run

    assert [r["overrides"]["seed"] for r in res["results"]] == [SCENE["seed"]] * 2
    run = tmp_path / "direct" / "run.h5"
    tp.run(tp.load_scene(scene_file).replace(**{"walls.top.load_N": 5.0}), output=run)
    assert res["results"][0]["overrides"]["walls.top.load_N"] == 5.0
    assert res["results"][0]["k_eff"] == pytest.approx(fit_run(run, robin=True)[0].k_eff,
                                                        rel=1e-12)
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


def test_killed_worker_is_reported_and_the_others_survive(scene_file, tmp_path, monkeypatch):
    # two cases on two workers: the first kills itself (SIGKILL, as the out-of-memory killer
    # would) while the second runs
    ids = [c["id"] for c in sweep.cases(SETS, 1, base_seed=SCENE["seed"])]
    assert ids[0] == KILLED
    out = tmp_path / "killed"
    monkeypatch.setattr(sweep, "_case_process", _worker_killed_at_start)
    res = sweep.run_sweep(scene_file, SETS, 1, out, workers=2)
    assert [f["id"] for f in res["failed"]] == [ids[0]]
    assert res["failed"][0]["exitcode"] == -signal.SIGKILL
    err = (out / ids[0] / "error.txt").read_text()
    assert "killed by SIGKILL (9)" in err and "worker process" in err
    assert sorted(r["id"] for r in res["results"]) == ids[1:]
    for cid in ids[1:]:
        r = json.loads((out / cid / "result.json").read_text())
        assert math.isfinite(r["k_eff"]) and r["k_eff"] > 0
        assert set(r["stages"]) == {"pack", "load", "heat"} and r["wall_time"] > 0
    assert main(["sweep", str(scene_file), "--set", "walls.top.load_N=5.0,50.0",
                 "-o", str(out), "--quiet"]) == 3        # the CLI: still failed, exit code 3
    monkeypatch.undo()                                       # the workers live again
    again = sweep.run_sweep(scene_file, SETS, 1, out, workers=2)   # resumes: the dead case only
    assert again["skipped"] == ids[1:] and not again["failed"]
    assert len(again["results"]) == 2 and not (out / ids[0] / "error.txt").exists()
    assert again["slope"] is not None


def test_pack_once_writes_a_bed_and_a_scene_that_loads_from_it(tmp_path):
    import h5py
    import tomli_w

    import tpd_taichi as tp
    from tpd_taichi.builder import build_bed

    d = make_scene({"particles.generate.nx": 8, "particles.generate.ny": 4,
                    "walls.top": {"mechanics": "piston", "load_N": 5.0, "max_speed": 0.02},
                    "stages": [{"kind": "pack", "max_time": 0.05, "damping": 300.0},
                               {"kind": "load", "max_time": 0.05, "damping": 300.0},
                               {"kind": "heat", "mechanics": "frozen", "duration": 3000.0,
                                "frames": 4}],
                    "sweep": {"set": {"walls.top.load_N": [5.0, 50.0]}}})
    src = tmp_path / "s.toml"
    src.write_text(tomli_w.dumps(d))
    res = sweep.pack_once(src, tmp_path / "pack")
    assert not res["reused"] and res["info"]["converged"]
    with h5py.File(res["packed"], "r") as f:
        x, r = f["x"][()], f["r"][()]
    sc = tp.load_scene(res["scene"])
    assert [s.kind for s in sc.stages] == ["load", "heat"] and sc.sweep["set"]
    assert sc.particles.generate.overlaps == "keep"
    bed = build_bed(sc)                        # a restart: the compressed contacts are kept
    assert np.array_equal(bed.x, x) and np.array_equal(bed.r, r)
    assert 0 < res["info"]["max_overlap_wall"] < 1e-2 and 0 < res["info"]["max_overlap_pair"] < 1e-2
    again = sweep.pack_once(src, tmp_path / "pack")       # reused, not packed again
    assert again["reused"] and again["info"]["fingerprint"] == res["info"]["fingerprint"]
    out = sweep.run_sweep(res["scene"], {"walls.top.load_N": [5.0]}, 1, tmp_path / "sw",
                          workers=1)                      # load + heat only, from the packing
    assert not out["failed"] and set(out["results"][0]["stages"]) == {"load", "heat"}
    assert out["results"][0]["k_eff"] > 0
    with pytest.raises(ValueError, match="identical replicas"):  # the seed no longer matters
        sweep.run_sweep(res["scene"], {"walls.top.load_N": [5.0]}, 2, tmp_path / "sw2")
    from tpd_taichi.cli import main as tpd

    assert tpd(["pack", str(src), "-o", str(tmp_path / "pack"), "--quiet"]) == 0  # the CLI
    d["particles"]["generate"]["nx"] = 9                  # packs differently: refused
    src.write_text(tomli_w.dumps(d))
    with pytest.raises(ValueError, match="different scene"):
        sweep.pack_once(src, tmp_path / "pack")
    assert tpd(["pack", str(src), "-o", str(tmp_path / "pack"), "--quiet"]) == 2


def _fake_results(out, sets, k_of_load):
    """Finished cases on disk (result.json, as a sweep writes them), so that a sweep over
    them runs nothing and only reports."""
    for c in sweep.cases(sets, 1, base_seed=SCENE["seed"]):
        load = c["overrides"]["walls.top.load_N"]
        (out / c["id"]).mkdir(parents=True)
        (out / c["id"] / "result.json").write_text(json.dumps(dict(
            id=c["id"], overrides=c["overrides"], load_N=load, k_eff=k_of_load(load),
            k_eff_err=1e-4, alpha=1e-8)))


def test_cli_sweep_prints_in_numeric_order_and_says_why_no_interval(scene_file, tmp_path,
                                                                    capsys):
    sets = {"walls.top.load_N": [30.0, 3.0, 10.0]}
    out = tmp_path / "three"
    _fake_results(out, sets, lambda F: 0.05 * F ** 0.3 * (1 + 0.01 * (F == 10.0)))
    assert main(["sweep", str(scene_file), "--set", "walls.top.load_N=30.0,3.0,10.0",
                 "-o", str(out), "--quiet"]) == 0
    lines = capsys.readouterr().out.splitlines()
    loads = [float(ln.split("load ")[1].split(" N")[0]) for ln in lines if " N, k_eff" in ln]
    assert loads == [3.0, 10.0, 30.0]                       # not the string order 10, 3, 30
    assert any("95 % interval [" in ln for ln in lines)
    out2 = tmp_path / "two"
    _fake_results(out2, {"walls.top.load_N": [3.0, 30.0]}, lambda F: 0.05 * F ** 0.3)
    assert main(["sweep", str(scene_file), "--set", "walls.top.load_N=3.0,30.0",
                 "-o", str(out2), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "nan" not in text
    assert "load exponent: 0.3000, no interval: the interval needs 3 or more (load, k_eff) " \
        "points; got 2" in text


def test_cli_sweep_refuses_seeds_on_a_swept_seed_before_running(scene_file, tmp_path, capsys):
    assert main(["sweep", str(scene_file), "--set", "seed=1,2", "--seeds", "2",
                 "-o", str(tmp_path / "o")]) == 2
    assert "'seed' is also a swept key" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_sweep_of_a_weightless_sphere_crystal_gives_the_hertz_exponent(tmp_path):
    """A sweep in 3-D through the CLI's runner: a square-layered fcc crystal of equal spheres
    without gravity, loaded by the piston alone, carries the load with every contact force
    proportional to it, so H = 2 k a ~ F^(1/3) at every contact and k_eff ~ load^(1/3)
    (physics notes, sect. 5). The fitted exponent must be 1/3 to within the small geometric
    change of the compressed crystal."""
    d = make_scene({
        "dimension": 3, "gravity": 0.0, "contact.tangential": "none",
        "particles.radius_spread": 0.0,
        "particles.generate": {"kind": "fcc", "layers": "square", "nx": 4, "ny": 4, "nz": 6,
                               "spacing": 1.0, "jitter": 0.0},
        "walls.top": {"mechanics": "piston", "load_N": 10.0, "max_speed": 0.02},
        "stages": [{"kind": "load", "max_time": 0.05, "damping": 300.0},
                   {"kind": "heat", "mechanics": "frozen", "duration": 400.0, "frames": 8}]})
    d["particles"].pop("length")
    p = tmp_path / "crystal.toml"
    p.write_text(tomli_w.dumps(d))
    res = sweep.run_sweep(p, {"walls.top.load_N": [10.0, 100.0, 1000.0]}, 1, tmp_path / "out",
                          workers=1)
    assert not res["failed"] and len(res["results"]) == 3
    assert res["slope"]["slope"] == pytest.approx(1.0 / 3.0, abs=0.02)
