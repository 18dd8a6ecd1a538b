"""A run killed with SIGKILL and resumed from its last checkpoint ends bit-identical to one that
never stopped: every frame, every series row and the final state, for a kill inside each kind
of stage loop (pack, load, their FIRE variants, frozen heat with each integrator, coupled heat).

The reference run is made in-process; each killed run is a subprocess that SIGKILLs itself at
a chosen progress tick (so it leaves its ``run.h5.part`` and a stale lock, as a real kill
does), and it is resumed in-process with ``Simulation.resume``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import tpd_taichi
from conftest import ROOT, make_scene, resume_point

STAGES = [
    {"kind": "pack", "max_time": 0.006, "damping": 200.0, "frames": 4, "series_every": 200},
    {"kind": "load", "max_time": 0.004, "damping": 200.0, "frames": 4, "series_every": 200},
    # FIRE keeps its step, mixing and counters in the checkpoint's progress; a tolerance it
    # cannot reach keeps it running to max_time
    {"kind": "pack", "name": "firepack", "method": "fire", "deposit": "drop",
     "max_time": 0.01, "force_tolerance": 1e-20, "frames": 4, "series_every": 200},
    {"kind": "load", "name": "fireload", "method": "fire", "max_time": 0.01,
     "force_tolerance": 1e-20, "frames": 4, "series_every": 200},
    {"kind": "heat", "name": "euler", "duration": 3000.0, "frames": 4, "series_every": 5},
    {"kind": "heat", "name": "rkl2", "integrator": "rkl2", "duration": 3000.0, "frames": 4,
     "dt_growth": 1.05},
    {"kind": "heat", "name": "implicit", "integrator": "implicit_euler", "duration": 3000.0,
     "frames": 4, "dt_growth": 1.05},
    {"kind": "heat", "name": "cn", "integrator": "crank_nicolson", "duration": 3000.0,
     "frames": 4, "dt_growth": 1.05},
    {"kind": "heat", "name": "exponential", "integrator": "exponential", "duration": 3000.0,
     "frames": 4, "dt_max": 300.0},   # one Krylov space over the stage: a resume rebuilds it
    {"kind": "heat", "name": "coupled", "mechanics": "coupled", "duration": 6e-4, "frames": 3,
     "series_every": 200},
]
SCENE = make_scene({"output.checkpoints": "frames", "particles.generate.nx": 6,
                    "particles.generate.ny": 4, "stages": STAGES,
                    "walls.top": {"mechanics": "piston", "load_N": 2.0},
                    "walls.left": {"thermal": "fixed", "temperature": 320.0, "on_at": 1000.0}})

KILLER = """
import os, signal, sys
import tpd_taichi as tp
from tpd_taichi.simulation import Simulation
scene = tp.Scene.from_dict({scene!r})
sim = Simulation(scene, output={out!r})
count = [0]
def tick(s, st):
    count[0] += 1
    if count[0] == {tick}:
        os.kill(os.getpid(), signal.SIGKILL)
sim.on_tick(tick)
sim.run()
"""


def _datasets(path: Path) -> dict:
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and not name.startswith("checkpoint"):
                out[name] = obj[()]
            elif isinstance(obj, h5py.Group) and name.startswith("frames/"):
                out[name + "@"] = dict(obj.attrs)
        f.visititems(visit)
        out["@status"] = f.attrs["status"]
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    from tpd_taichi.simulation import Simulation

    d = tmp_path_factory.mktemp("ref")
    sim = Simulation(tpd_taichi.Scene.from_dict(SCENE), output=d / "run.h5")
    ticks = []
    sim.on_tick(lambda s, st: ticks.append(st.name))
    sim.run()
    final = sim.particles()
    return dict(path=d / "run.h5", data=_datasets(d / "run.h5"), ticks=ticks, final=final)


@pytest.mark.parametrize("stage", [
    pytest.param("pack", marks=pytest.mark.slow), "load", "firepack", "fireload",
    pytest.param("euler", marks=pytest.mark.slow), pytest.param("rkl2", marks=pytest.mark.slow),
    pytest.param("implicit", marks=pytest.mark.slow), "cn", "exponential", "coupled"])
def test_killed_run_resumes_bit_identically(reference, tmp_path, stage):
    from tpd_taichi.simulation import Simulation

    ticks = reference["ticks"]
    inside = [k + 1 for k, name in enumerate(ticks) if name == stage]
    assert len(inside) >= 3, f"stage {stage} has too few ticks to kill inside it"
    tick = inside[(3 * len(inside)) // 4]  # after a frame of the stage, before its end
    out = tmp_path / "run.h5"
    code = KILLER.format(scene=SCENE, out=str(out), tick=tick)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == -9, r.stderr[-2000:]
    part = tmp_path / "run.h5.part"
    assert part.exists() and not out.exists()
    sim = Simulation.resume(out)
    index, progress = resume_point(sim)
    assert sim.scene.stages[index].name == stage
    assert progress is not None               # resumed inside the stage, not at its start
    sim.run()
    got = _datasets(out)
    ref = reference["data"]
    assert got["@status"] == "complete"
    assert set(got) == set(ref)
    differ = [k for k in ref if k != "@status" and not _equal(ref[k], got[k])]
    assert not differ, f"differs after resume: {differ[:8]}"
    final = sim.particles()
    for k in ("x", "v", "omega", "T"):
        assert np.array_equal(final[k], reference["final"][k]), k


def test_damaged_writes_after_the_checkpoint_are_dropped_by_rebuilding_the_file(
        reference, tmp_path, monkeypatch):
    """A kill in the middle of a write can leave the objects being written damaged (HDF5
    metadata pointing past the end of the file: "Couldn't delete link (addr overflow ...)"
    in a CI run of 24 December 2026), so that the resume cannot delete them. Simulated
    here: the killed run's file gets a frame, series rows and a stage log after its
    checkpoint, and deleting any frame fails. The resume rebuilds the file from what the
    checkpoint covers and ends bit-identical to the run that never stopped, attributes
    included."""
    from tpd_taichi.simulation import Simulation

    ticks = reference["ticks"]
    inside = [k + 1 for k, name in enumerate(ticks) if name == "cn"]
    out = tmp_path / "run.h5"
    code = KILLER.format(scene=SCENE, out=str(out), tick=inside[(3 * len(inside)) // 4])
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == -9, r.stderr[-2000:]
    with h5py.File(tmp_path / "run.h5.part", "r+") as f:  # writes after the checkpoint
        names = sorted(f["frames"], key=int)
        f.copy(f["frames"][names[-1]], f["frames"], name=f"{int(names[-1]) + 1:05d}")
        for ds in f["series"].values():
            ds.resize(ds.shape[0] + 3, axis=0)
        f["stages"].create_group("stray")
    refused = []
    delete = h5py.Group.__delitem__

    def damaged(self, name):
        if self.name == "/frames":
            refused.append(name)
            raise OSError("Couldn't delete link (addr overflow, simulated)")
        return delete(self, name)

    monkeypatch.setattr(h5py.Group, "__delitem__", damaged)
    sim = Simulation.resume(out)
    assert refused, "the resume did not try to delete the frame after the checkpoint"
    monkeypatch.setattr(h5py.Group, "__delitem__", delete)
    sim.run()
    got, ref = _datasets(out), reference["data"]
    assert got["@status"] == "complete" and set(got) == set(ref)
    differ = [k for k in ref if k != "@status" and not _equal(ref[k], got[k])]
    assert not differ, f"differs after resume: {differ[:8]}"
    with h5py.File(out, "r") as a, h5py.File(reference["path"], "r") as b:
        attrs = lambda f: {n: dict(o.attrs) for n, o in  # noqa: E731
                           [("/", f), ("series", f["series"])] + list(f["series"].items())}
        ga, gb = attrs(a), attrs(b)
        for d in (ga, gb):
            d["/"].pop("created", None)
        assert ga.keys() == gb.keys()
        assert all(_equal(ga[k], gb[k]) for k in ga), "attributes lost or changed"
        assert set(a["stages"]) == set(b["stages"]), "a stage log written after the checkpoint"

def _equal(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (bytes, str)):
        return a == b
    return np.array_equal(np.asarray(a), np.asarray(b))


def test_resume_refuses_a_complete_run_and_a_run_without_checkpoints(reference, tmp_path):
    from tpd_taichi.simulation import Simulation

    with pytest.raises(ValueError, match="complete; nothing to resume"):
        Simulation.resume(reference["path"])
    d = make_scene({"output.checkpoints": "none"})
    sim = Simulation(tpd_taichi.Scene.from_dict(d), output=tmp_path / "run.h5", max_steps=5)
    sim.run()
    with h5py.File(tmp_path / "run.h5", "r+") as f:
        f.attrs["status"] = "interrupted"
    with pytest.raises(ValueError, match="no checkpoint"):
        Simulation.resume(tmp_path / "run.h5")
