"""The paper's bed at five loads (Figure 6): k_eff rises with the piston load, with an exponent
near the Hertz 1/3 against the mean contact force and a lower one against the load (the bed's
own weight is comparable to the light loads).

The 200 x 100 bed of ``scenes/paper_fig6_sweep.toml`` is packed once
(:func:`tpd_taichi.sweep.pack_once`, about 6 min on this project's 2-core machine) and every load
runs the load and frozen heat stages from that packing (:func:`tpd_taichi.sweep.run_sweep`, one
case at a time, 2.5-4 min each): about 16-25 min in all. Set ``TPD_PAPER_LOADS_OUT`` to a folder to
keep the packing and the cases: a rerun then reuses them (the pack and the sweep both resume).
"""

import math
import os
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT
from tpd_taichi.sweep import load_slope, pack_once, run_sweep

LOADS_KG = [1.0, 3.0, 10.0, 30.0, 100.0]
G = 9.80665


@pytest.mark.slow
def test_paper_bed_k_eff_rises_with_load_near_the_hertz_exponent(tmp_path):
    out = Path(os.environ.get("TPD_PAPER_LOADS_OUT") or tmp_path)
    pk = pack_once(ROOT / "scenes" / "paper_fig6_sweep.toml", out / "pack")
    assert pk["info"]["converged"], pk["info"]["reason"]
    assert 0 < pk["info"]["max_overlap_wall"] < 1e-2   # a settled, compressed bed
    res = run_sweep(pk["scene"], {"walls.top.load_kg": LOADS_KG}, 1, out / "sweep", workers=1)
    assert not res["failed"], res["failed"]
    rs = sorted(res["results"], key=lambda r: r["load_N"])
    assert [r["load_N"] for r in rs] == pytest.approx([kg * G for kg in LOADS_KG], rel=1e-9)
    for r in rs:
        # the load stage ended on its criterion: piston force within tolerance of the target,
        # vertical force balance (walls against weight + load) and kinetic energy below threshold
        # (at 1 and 3 kg only with a servo that does not feed back its own dashpot force: the
        # README's light-load servo issue)
        load = r["stages"]["load"]
        assert load["converged"], f"{r['id']}: {load['reason']}"
        assert math.isfinite(r["k_eff"]) and r["k_eff"] > 0
        assert r["residual_rms"] < 0.02, r["id"]          # the EMA slab describes the profiles
    F = np.array([r["load_N"] for r in rs])
    k = np.array([r["k_eff"] for r in rs])
    fn = np.array([r["mean_contact_force"] for r in rs])
    assert np.all(np.diff(k) > 0), k                       # monotonic in the load
    assert np.all(np.diff(fn) > 0), fn
    # The exponent against the mean contact force. Hertz point contacts on a fixed network
    # conduct H = 2 k a with a ~ f^(1/3), so k_eff ~ <f>^(1/3) exactly (physics notes, section
    # 5; tests/physics/test_lattice_exponent.py). A disordered bed gains contacts as it is
    # pressed, which pushes the exponent above 1/3 (the paper measured 0.37 against the load),
    # while uneven loading (force chains, rattlers) can flatten it; the five-point fit adds a
    # few hundredths. 0.2-0.6 keeps all of that and rejects the alternatives that would mean a
    # wrong model: no force dependence (0), line contact (about 0.06), H linear in f (1).
    s_fn = load_slope(fn, k)
    assert 0.2 < s_fn["slope"] < 0.6, s_fn
    # Against the piston load the exponent is lower: the bed's own weight (20 000 cylinders,
    # 79 N, half of it over the mean contact) is comparable to the light loads (1 kg = 9.8 N),
    # so the contact forces go as F + ~W/2 and k_eff barely moves at the light end (local
    # exponent near 0 at 1-3 kg) while it tends to 1/3 once F >> W. Over 1-100 kg that gives
    # about 1/3 x 0.6 = 0.2 (0.6: the mean of d ln(F + W/2) / d ln F = F / (F + W/2) over the
    # loads): the band is 0.1-0.45, below the contact-force exponent, and the local exponent
    # must grow with the load.
    sl = res["slope"]
    assert 0.1 < sl["slope"] < 0.45 and sl["slope"] < s_fn["slope"], (sl, s_fn)
    local = np.diff(np.log(k)) / np.diff(np.log(F))
    assert local[-1] > local[0] and 0.2 < local[-1] < 0.6, local
