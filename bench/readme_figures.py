"""The figures README.md quotes, regenerated from the runs its commands write.

    python bench/readme_figures.py                    # print every block it can compute
    python bench/readme_figures.py --write            # and put them into README.md
    python bench/readme_figures.py --only quickstart-fit --root /tmp/work

README.md marks each generated block as ``<!-- readme-figures: NAME -->`` ... ``<!--
/readme-figures -->``. The blocks, the run each is computed from (relative to ``--root``,
default the current folder) and the README command that writes it:

* ``quickstart-fit``: the Dirichlet and Robin EMA fits of ``outputs/quickstart/run.h5``
  (``tpd run --force``, about 5 s);
* ``paper-fit``: the same for ``outputs/paper_bed/run.h5``
  (``tpd run scenes/paper_bed.toml --force``, about 75 s);
* ``paper-sweep``: k_eff at each load and the load exponents (against the piston load and
  against the mean contact force) of the pack-once sweep in
  ``outputs/paper_fig6_from_pack_sweep`` (``tpd pack scenes/paper_fig6_sweep.toml -o
  outputs/paper_fig6_pack`` then ``tpd sweep outputs/paper_fig6_pack/paper_fig6_from_pack.toml
  --workers 1``, about 4 min).

A block whose run is missing is skipped (and left as it is by ``--write``), with a note on
stderr. Timings are not generated: they depend on the machine. ``tests/test_readme.py`` checks
the quickstart block in the fast test set and the other two with ``-m slow``.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
G = 9.80665
BLOCK = re.compile(r"(<!-- readme-figures: (?P<name>[\w-]+) -->\n)(?P<body>.*?)"
                   r"(<!-- /readme-figures -->)", re.S)


def num(v: float, digits: int = 3) -> str:
    """``2.78e-8`` (no zero-padded exponent), ``0.0955``, ``35.2``."""
    if v == 0 or not math.isfinite(v):
        return str(v)
    if abs(v) < 1e-3 or abs(v) >= 1e5:
        m, e = f"{v:.{digits - 1}e}".split("e")
        return f"{m}e{int(e)}"
    return f"{v:.{digits}g}"


def _scene(run: Path) -> dict:
    import h5py

    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    with h5py.File(run, "r") as f:
        text = f["scene"][()]
    return tomllib.loads(text.decode() if isinstance(text, bytes) else text)


def _fits(run: Path) -> tuple:
    from tpd_taichi.analysis import fit_run

    return fit_run(run, robin=False)[0], fit_run(run, robin=True)[0]


def _heat(scene: dict) -> dict:
    return next(s for s in scene["stages"] if s["kind"] == "heat")


def quickstart_fit(root: Path) -> str:
    run = root / "outputs" / "quickstart" / "run.h5"
    sc = _scene(run)
    d, r = _fits(run)
    return (f"For the quickstart bed ({sc['walls']['top']['load_kg']:g} kg on "
            f"{sc['particles']['generate']['nx']} columns, {_heat(sc)['duration']:g} s of "
            f"heating) the Dirichlet fit gives alpha = {num(d.alpha)} m^2/s, k_eff = "
            f"{num(d.k_eff)} W/(m K), residual rms {num(d.residual_rms)} in theta; the Robin fit "
            f"alpha = {num(r.alpha)} m^2/s, Bi_w = {num(r.bi)}, k_eff = {num(r.k_eff)} W/(m K), "
            f"residual rms {num(r.residual_rms)}.\n")


def paper_fit(root: Path) -> str:
    run = root / "outputs" / "paper_bed" / "run.h5"
    sc = _scene(run)
    g = sc["particles"]["generate"]
    d, r = _fits(run)
    h = _heat(sc)
    return (f"For the paper bed ({sc['walls']['top']['load_kg']:g} kg, {g['nx'] * g['ny']} "
            f"cylinders, {h['frames']} frames over {h['duration'] / 3600:.0f} h): Dirichlet "
            f"alpha = {num(d.alpha)} m^2/s, k_eff = {num(d.k_eff)} W/(m K), residual rms "
            f"{num(d.residual_rms)}; Robin alpha = {num(r.alpha)} m^2/s, Bi_w = {num(r.bi)}, "
            f"k_eff = {num(r.k_eff)} W/(m K), residual rms {num(r.residual_rms)}.\n")


def paper_sweep(root: Path) -> str:
    from tpd_taichi.sweep import load_slope

    out = root / "outputs" / "paper_fig6_from_pack_sweep"
    res = sorted((json.loads(p.read_text()) for p in out.glob("*/result.json")),
                 key=lambda r: r["load_N"])
    if len(res) < 3:
        raise FileNotFoundError(f"{out}: fewer than 3 finished cases")
    F = np.array([r["load_N"] for r in res])
    k = np.array([r["k_eff"] for r in res])
    fc = np.array([r["mean_contact_force"] for r in res])
    rms = [r["residual_rms"] for r in res]
    by_load, by_force = load_slope(F, k), load_slope(fc, k)
    local = np.diff(np.log(k)) / np.diff(np.log(F))
    import h5py

    case = out / res[0]["id"] / "run.h5"
    with h5py.File(case, "r") as f:
        weight = float(np.sum(f["particles/m"][()])) * G
    kg = ", ".join(f"{v / G:g}" for v in F)

    def ci(s):
        return f"[{s['ci'][0]:.2f}, {s['ci'][1]:.2f}]"
    return (f"Measured on the paper bed (200 x 100, packed once, loads {kg} kg): k_eff = "
            f"{', '.join(f'{v:.4f}' for v in k)} W/(m K) (EMA residual rms "
            f"{min(rms):.4f}-{max(rms):.4f}). The load exponent is **{by_load['slope']:.2f}** "
            f"{ci(by_load)} against the piston load, but **{by_force['slope']:.2f}** "
            f"{ci(by_force)} against the mean contact force: the bed's own weight "
            f"({weight:.0f} N) is comparable to the light loads, so the contact forces grow "
            f"more slowly than the load (the slope between neighbouring loads rises from "
            f"{local.min():.2f} to {local.max():.2f}).\n")


BLOCKS = {"quickstart-fit": quickstart_fit, "paper-fit": paper_fit, "paper-sweep": paper_sweep}


def blocks_in(text: str) -> dict[str, str]:
    """The generated blocks of a README text: name -> body."""
    return {m.group("name"): m.group("body") for m in BLOCK.finditer(text)}


def replace_blocks(text: str, new: dict[str, str]) -> str:
    """The README text with the named blocks' bodies replaced (the others kept)."""
    def sub(m):
        body = new.get(m.group("name"), m.group("body"))
        return m.group(1) + body + m.group(4)
    return BLOCK.sub(sub, text)


def compute(root: Path, only=None) -> dict[str, str]:
    """Every block whose run exists under root (or the ``only`` ones): name -> body, wrapped
    at 96 columns like the rest of the README."""
    import textwrap

    out = {}
    for name, fn in BLOCKS.items():
        if only and name not in only:
            continue
        try:
            out[name] = textwrap.fill(fn(root).strip(), width=96, break_long_words=False,
                                      break_on_hyphens=False) + "\n"
        except (FileNotFoundError, OSError, KeyError, StopIteration) as e:
            print(f"readme_figures: {name}: skipped ({type(e).__name__}: {e})", file=sys.stderr)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", default=".", help="folder whose outputs/ holds the runs")
    ap.add_argument("--only", action="append", choices=tuple(BLOCKS), help="only this block")
    ap.add_argument("--write", action="store_true", help="put the blocks into README.md")
    ap.add_argument("--readme", default=str(ROOT / "README.md"))
    a = ap.parse_args(argv)
    new = compute(Path(a.root), a.only)
    for name, body in new.items():
        print(f"<!-- readme-figures: {name} -->\n{body}<!-- /readme-figures -->")
    if a.write:
        p = Path(a.readme)
        text = p.read_text()
        missing = set(new) - set(blocks_in(text))
        if missing:
            print(f"readme_figures: {p} has no block {sorted(missing)}", file=sys.stderr)
            return 2
        p.write_text(replace_blocks(text, new))
        print(f"wrote {sorted(new)} into {p}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
