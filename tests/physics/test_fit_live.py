"""The EMA fit of a live Simulation equals the fit of its run file (same frames, same numbers),
and both recover the diffusivity order of magnitude of the bed's own conductance network."""

import pytest

from conftest import make_scene, simulation
from tpd_taichi.analysis import fit_run, fit_simulation, record_frames


def test_live_fit_equals_run_file_fit(tmp_path):
    d = make_scene({"particles.generate.nx": 10, "particles.generate.ny": 6,
                    "stages": [{"kind": "pack", "max_time": 0.02, "damping": 200.0},
                               {"kind": "heat", "mechanics": "frozen", "duration": 3000.0,
                                "frames": 6, "integrator": "crank_nicolson"}]})
    run = tmp_path / "run.h5"
    sim = simulation(d, output=run)
    rec = record_frames(sim)
    sim.run()
    live, data = fit_simulation(sim, rec, robin=True)
    disk, _ = fit_run(run, robin=True)
    assert len(data["profiles"]) == 6          # the pack's end frame is not heated: skipped
    assert live.alpha == pytest.approx(disk.alpha, rel=1e-12)
    assert live.k_eff == pytest.approx(disk.k_eff, rel=1e-12)
    assert 1e-9 < live.alpha < 1e-6
