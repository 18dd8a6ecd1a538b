"""Fast static stages (pack and load): FIRE minimisation, the geometric drop deposition and the
stage step, against closed forms: a column of particles under gravity carries its weight
contact by contact, the walls carry the bed, a stage that cannot converge says so, and the
dynamic route stays what it was."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

import tpd_taichi
from conftest import R0, L0, SS304, make_scene, particle_scene, simulation
from tpd_taichi.builder import drop

G = 9.81


def _column(tmp_path, n=6, method="fire", **stage):
    """n equal cylinders stacked with gaps in a box 2.4 r wide (no side contacts)."""
    r = np.full(n, R0)
    x = np.stack([np.full(n, 1.2 * R0), R0 * 1.001 + np.arange(n) * 2.03 * R0], axis=1)
    st = {"kind": "pack", "method": method, "deposit": "none", "max_time": 0.2,
          "damping": 200.0, **stage}
    d = particle_scene(tmp_path, x, r, width=2.4 * R0, height=2.2 * R0 * n + 4 * R0,
                       gravity=G, material=dict(SS304, restitution=0.3), stages=[st])
    return simulation(d, threads=1)


@pytest.mark.parametrize("method", ["fire", pytest.param("dynamic", marks=pytest.mark.slow)])
def test_column_carries_its_weight_contact_by_contact(tmp_path, method):
    tol = 1e-6 if method == "fire" else None
    sim = _column(tmp_path, method=method, **({"force_tolerance": tol} if tol else {}))
    info = sim.run_stage("pack")
    assert info["converged"], info["reason"]
    mg = float(sim.mass[0]) * G
    n = sim.n
    walls = sim.walls()
    assert walls["force"][2, 1] == pytest.approx(n * mg, rel=2e-3)       # the floor: N m g
    assert abs(walls["force"][0, 0]) + abs(walls["force"][1, 0]) == 0.0  # no side contact
    c = sim.contacts()
    order = np.argsort(c["i"])
    # the contact above particle k carries the n - 1 - k particles above it
    got = (c["fn"] + c["fd"])[order]
    want = mg * (n - 1 - np.arange(n - 1))
    # FIRE stops at an rms net force of tol m g per particle: n tol m g along the column
    atol = n * tol if tol else 2e-2  # the KE criterion leaves about 1 % on the lowest one
    assert np.allclose(got, want, rtol=0, atol=atol * mg), (got / mg, want / mg)
    if method == "fire":
        assert sim.residual_force() < tol
        assert sim.checks["pack_fire_restarts"] >= 1   # a falling column overshoots once
        assert np.all(sim.particles()["v"] == 0.0)


def test_drop_rests_every_particle_on_the_floor_or_one_below():
    rng = np.random.default_rng(3)
    for dim in (2, 3):
        n = 300
        r = rng.uniform(0.9, 1.1, n)
        x = np.concatenate([rng.uniform(1.2, 9, (n, dim - 1)), rng.uniform(1.2, 60, (n, 1))],
                           axis=1)
        keep = [0]  # a non-overlapping start: greedy thinning
        for i in range(1, n):
            d = np.linalg.norm(x[keep] - x[i], axis=1)
            if np.all(d > r[keep] + r[i]):
                keep.append(i)
        x, r = x[keep], r[keep]
        y = drop(x, r, floor=0.0)
        assert np.array_equal(y[:, :-1], x[:, :-1])          # straight down
        assert np.all(y[:, -1] <= x[:, -1])                  # never up
        d = np.linalg.norm(y[:, None] - y[None], axis=2) - (r[:, None] + r[None])
        np.fill_diagonal(d, np.inf)
        assert d.min() > -1e-9                               # no overlap
        below = (d < 1e-9) & (y[None, :, -1] < y[:, None, -1])
        on_floor = np.abs(y[:, -1] - r) < 1e-12
        assert np.all(on_floor | below.any(axis=1))          # resting on something
        assert y[:, -1].max() < x[:, -1].max()


def test_fire_pack_with_drop_balances_the_walls(tmp_path):
    d = make_scene({"particles.generate.nx": 8, "particles.generate.ny": 5,
                    "stages": [{"kind": "pack", "method": "fire", "deposit": "drop",
                                "max_time": 0.2}]})
    sim = simulation(d, threads=1)
    info = sim.run_stage("pack")
    assert info["converged"], info["reason"]
    wf = sim.walls()["force"]
    assert wf[:, 1].sum() == pytest.approx(sim.weight, rel=1e-2)   # the walls carry the bed
    assert abs(wf[:, 0].sum()) < 1e-2 * sim.weight                  # and push it sideways 0
    assert sim.residual_force() < 1e-3


@pytest.mark.parametrize("method", ["fire", "dynamic"])
def test_a_load_that_cannot_be_reached_warns_with_the_stage_and_balance(method):
    d = make_scene({"particles.generate.nx": 6, "particles.generate.ny": 4,
                    "walls.top": {"mechanics": "piston", "load_N": 50.0, "max_speed": 1e-4},
                    "stages": [{"kind": "pack", "max_time": 0.05, "damping": 200.0},
                               {"kind": "load", "method": method, "max_time": 0.002}]})
    sim = simulation(d, threads=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim.run_stage("pack")
    with pytest.warns(RuntimeWarning, match=r"stage 'load': not converged .*balance .*piston "
                      r"force 0\.\d+ of the target"):
        info = sim.run_stage("load")
    assert not info["converged"]


def test_fast_is_the_default_and_spells_out_as_drop_and_steps():
    """method = fast is the drop deposition plus the larger steps of the real dynamics: the
    same bed, bit for bit, as dynamic with those keys given."""
    a = simulation(make_scene(), max_steps=3000, threads=1)
    b = simulation(make_scene({"stages": [{"kind": "pack", "max_time": 0.01, "damping": 200.0,
                                           "method": "dynamic", "deposit": "drop",
                                           "step_fraction": 1.0}]}), max_steps=3000,
                   threads=1)
    assert a.scene.stages[0].method == "fast"
    for s in (a, b):
        s.run_stage("pack")
    assert a.stage_log["pack"]["dt"] == pytest.approx(a.checks["dt_rayleigh"], rel=1e-12)
    assert np.array_equal(a.particles()["x"], b.particles()["x"])


def test_step_fraction_sets_the_dynamic_stage_step():
    d = make_scene({"stages": [{"kind": "pack", "max_time": 0.01, "step_fraction": 0.5,
                                "method": "dynamic"}]})
    sim = simulation(d, max_steps=100, threads=1)
    info = sim.run_stage("pack")
    assert info["dt"] == pytest.approx(0.5 * sim.checks["dt_rayleigh"], rel=1e-12)
    assert sim.time == pytest.approx(100 * info["dt"], rel=1e-12)


def _loose_spheres(n=300, width=0.015, top=0.06, seed=5):
    rng = np.random.default_rng(seed)
    r = R0 * rng.uniform(0.95, 1.05, n)
    x = np.concatenate([rng.uniform(1.1 * R0, width - 1.1 * R0, (n, 2)),
                        rng.uniform(1.1 * R0, top, (n, 1))], axis=1)
    keep = [0]
    for i in range(1, n):
        if np.all(np.linalg.norm(x[keep] - x[i], axis=1) > r[keep] + r[i]):
            keep.append(i)
    return x[keep], r[keep]


def test_roll_deposit_starts_a_poured_3d_bed_at_rest(tmp_path):
    """deposit = roll: the spheres rest stably before the first step (each on the floor or on
    supports that hold it), so the pack only settles the elastic overlaps: a few hundred
    steps where a dropped pour rolls into its nests for thousands; the walls carry the bed."""
    x, r = _loose_spheres()
    steps = {}
    for how in ("roll", "drop"):
        st = {"kind": "pack", "method": "fast", "deposit": how, "max_time": 0.01,
              "damping": 50.0, "ke_threshold": 1e-10}
        d = particle_scene(tmp_path, x, r, width=0.015, depth=0.015, height=0.07, gravity=G,
                           material=dict(SS304, restitution=0.3), stages=[st])
        sim = simulation(d, threads=1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            info = sim.run_stage("pack")
        steps[how] = (info["converged"], sim.stage_log["pack"]["steps"])
        if how == "roll":
            assert info["converged"], info["reason"]
            assert sim.checks["pack_deposit_unsettled"] == 0
            wf = sim.walls()["force"]
            assert wf[:, -1].sum() == pytest.approx(sim.weight, rel=1e-2)
    assert steps["roll"][1] * 5 < steps["drop"][1], steps


def test_roll_deposit_that_does_not_fit_the_box_names_the_key():
    # a dense hex lattice with a radius spread (its box 10 % above its top): rolled one by
    # one, the disks pack looser than the lattice (measured: 0.0313 m against 0.0311 m)
    d = make_scene({"particles.generate.nx": 30, "particles.generate.ny": 10,
                    "particles.generate.spacing": 1.001, "particles.radius_spread": 0.01,
                    "stages": [{"kind": "pack", "deposit": "roll", "max_time": 0.01}]})
    sim = simulation(d, threads=1)
    with pytest.raises(tpd_taichi.SceneError, match=r"stages\[0\]\.deposit: got 'roll'.*box "
                       r"top.*box\.height"):
        sim.run_stage("pack")


@pytest.mark.parametrize("dim", [2, 3])
def test_spin_damping_decays_a_free_spin_exponentially(tmp_path, dim):
    """A lone particle spinning in an empty box (no gravity, no contact): with spin_damping
    gamma_s its spin decays as exp(-gamma_s t) (the torque -gamma_s I omega), its velocity
    only by the translational damping; with spin_damping 0 (the default) the spin is kept
    exactly."""
    x = np.full((1, dim), 0.01)
    w0 = 40.0 if dim == 2 else np.array([[10.0, -30.0, 20.0]])
    for gamma in (0.0, 500.0):
        st = {"kind": "pack", "deposit": "none", "method": "dynamic", "max_time": 0.01,
              "damping": 0.0, "spin_damping": gamma, "ke_threshold": 1e-300}
        d = particle_scene(tmp_path, x, np.array([R0]), width=0.02, depth=0.02, height=0.02,
                           stages=[st])
        sim = simulation(d, threads=1, max_steps=2000)
        sim.set_state(omega=np.full(1, w0) if dim == 2 else w0,
                      v=np.full((1, dim), 1e-3))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim.run_stage("pack")
        dt = sim.stage_log["pack"]["dt"]
        t = sim.stage_log["pack"]["steps"] * dt
        p = sim.particles()
        want = np.asarray(w0, float).ravel() * math.exp(-gamma * t)
        # the torque is evaluated from the half-kicked spin: an error of order gamma_s dt
        # per unit of decay (measured 5.7e-5 here, gamma_s t = 0.35, gamma_s dt = 1.8e-4)
        assert gamma * t > 0.3 or gamma == 0
        assert np.allclose(np.ravel(p["omega"]), want, rtol=gamma * dt, atol=0), (gamma, t)
        assert np.all(np.abs(p["v"] - 1e-3) < 1e-15)          # no translational damping
