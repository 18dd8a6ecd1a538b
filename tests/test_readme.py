"""README.md works by copy-paste, and the figures it quotes are current.

What runs, and how:

* Every command of the README's ```bash blocks after the first (the set-up block: create and
  activate the virtual environment) runs in order with bash, one line one command (a line
  ending in a backslash continues), in a fresh temporary folder that holds a copy of the
  project's ``scenes/``, ``bench/``, ``examples/``, ``outputs/README.md`` and ``README.md``.
  ``tpd`` and ``python`` are small scripts on PATH that run ``sys.executable -m tpd_taichi`` and
  ``sys.executable`` with this checkout on PYTHONPATH: what ``. .venv/bin/activate`` gives.
* Every command must exit 0, and the whole sequence runs a second time in the same folder:
  no documented command may be refused when it is run again.
* A command seen before in the same pass (``tpd run --force`` is in two blocks) runs once per
  pass; ``python -m pytest`` (the test suite itself) is skipped.
* The only change made to a command, and only where named here: ``tpd run``, ``tpd sweep`` and
  ``tpd pack`` on a scene other than the quickstart (no scene, or scenes/quickstart.toml) get
  ``--max-steps 50`` appended unless they give ``--max-steps`` themselves. The paper bed takes
  8 minutes as written, its sweeps 20-50.
  ``python bench/vs_lammps.py`` gets ``--sizes 2000 --steps 100`` appended (the last
  ``--sizes`` wins): as written it runs 20k and 100k beds in both codes, minutes each.
* Unless the commands run at full length, the commands so shortened (the benchmark, the runs
  on other scenes than the quickstart) also compile as the rest of the suite does (conftest's
  TEST_ENV), and share its kernels; the others (the quickstart's, whose run the figure check
  reads, and every command that compiles nothing) drop TEST_ENV: they run as written. The
  compile settings change a packed bed in its last bits, which a packing amplifies: the
  quickstart's fitted diffusivity moved by 2 % under them, past the figure check's 1 %. The
  shortened commands print figures that no test checks. With an empty kernel cache, one
  process, back to back: the fast test 172 s with only the benchmark so compiled, 122 s
  with the shortened runs too (25 December 2026); the benchmark's kernels alone were 49 s
  of 175 s before.
* In the fast set (:func:`test_readme_commands`), ``tpd sweep`` and ``tpd pack`` commands are
  only parsed (every argument valid for ``tpd``): each case starts a process of its own, about
  10 s even with the cap, and their code is tested in test_sweep.py.
  :func:`test_readme_commands_with_sweeps` (slow) runs them too, with the cap;
  :func:`test_readme_commands_full_length` (slow) runs every command exactly as written (an
  hour or more) and then checks the paper-bed figures.
* The ```python blocks run once (after the first pass), the ```toml blocks are validated with
  ``tpd validate``.

Figures: the README's ``<!-- readme-figures: NAME -->`` blocks are what
``bench/readme_figures.py`` computes from the runs those commands write; the fast test checks
the quickstart's fit on the run the commands just made, the slow full-length test the paper
bed's fit and its sweep. Numbers must agree within 1 % (the README prints 3-4 digits), the
words exactly. Regenerate with ``python bench/readme_figures.py --write``.

The fast test is the longest of the fast set: four quickstart-sized runs and the 50-step paper
bed, twice, the LAMMPS comparison at 2 000 particles, the Python block once, and about 20
short commands, each a process of its own; on 20 December 2026 it ended the 2-worker CI run
(20.7 min of tests) although it started first (2 min 48 s when it was first timed, before the 3-D
commands and the benchmark joined the README).
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT, suite_only_env

README = ROOT / "README.md"
CAP = ["--max-steps", "50"]
SLOW_VERBS = ("sweep", "pack")        # a process per case: parsed only in the fast test
SHELL_SPECIAL = set("|&;<>()$`")


def blocks(lang: str, text: str | None = None) -> list[str]:
    """The bodies of the README's ```lang blocks, in order."""
    text = README.read_text() if text is None else text
    return [m.group(1) for m in re.finditer(rf"^```{lang}\n(.*?)^```", text, re.S | re.M)]


def commands(text: str | None = None) -> list[str]:
    """Every command of the ```bash blocks after the first (the set-up block)."""
    out = []
    for body in blocks("bash", text)[1:]:
        pending = ""
        for line in body.splitlines():
            if line.rstrip().endswith("\\"):
                pending += line.rstrip()[:-1].strip() + " "
                continue
            line, pending = pending + line.strip(), ""
            if line.strip() and not line.lstrip().startswith("#"):
                out.append(line.strip())
    return out


def _words(cmd: str) -> list[str]:
    return shlex.split(cmd, comments=True)


def is_quickstart(words: list[str]) -> bool:
    """A tpd command on the quickstart scene: no .toml argument, or scenes/quickstart.toml."""
    scenes = [w for w in words[2:] if w.endswith(".toml")]
    return not scenes or all(Path(s).name == "quickstart.toml" for s in scenes)


BENCH_CAP = {"bench/vs_lammps.py": ["--sizes", "2000", "--steps", "100"]}


def is_bench(words: list[str]) -> bool:
    """A benchmark of BENCH_CAP run with python."""
    return len(words) >= 2 and words[0] == "python" and words[1] in BENCH_CAP


def prepared(cmd: str) -> str:
    """The command as the test runs it: ``--max-steps 50`` appended to ``tpd run|sweep|pack``
    on a scene other than the quickstart, ``--sizes 2000 --steps 100`` to the LAMMPS
    comparison (see the module docstring), else as written."""
    w = _words(cmd)
    if is_bench(w):
        cap = BENCH_CAP[w[1]]
    elif len(w) >= 2 and w[0] == "tpd" and w[1] in ("run", "sweep", "pack") \
            and not is_quickstart(w) and "--max-steps" not in w:
        cap = CAP
    else:
        return cmd
    assert not SHELL_SPECIAL & set(cmd.split("#")[0]), \
        f"{cmd!r}: a capped command must be a plain command line (no pipes or redirections)"
    return shlex.join(w + cap)


def _workspace(tmp: Path) -> tuple[Path, dict]:
    work = tmp / "project"
    work.mkdir()
    for d in ("scenes", "bench", "examples"):
        shutil.copytree(ROOT / d, work / d, ignore=shutil.ignore_patterns("__pycache__"))
    (work / "outputs").mkdir()
    shutil.copy(ROOT / "outputs" / "README.md", work / "outputs" / "README.md")
    shutil.copy(README, work / "README.md")
    bin_ = tmp / "bin"
    bin_.mkdir()
    for name, target in (("tpd", f'"{sys.executable}" -m tpd_taichi'),
                         ("python", f'"{sys.executable}"')):
        p = bin_ / name
        p.write_text(f'#!/bin/sh\nexec {target} "$@"\n')
        p.chmod(0o755)
    env = dict(os.environ, PATH=f"{bin_}{os.pathsep}{os.environ.get('PATH', '')}",
               PYTHONPATH=str(ROOT) + (os.pathsep + os.environ["PYTHONPATH"]
                                       if os.environ.get("PYTHONPATH") else ""),
               TPD_PROGRESS_EVERY="60")
    env.pop("DISPLAY", None)
    for k in suite_only_env():  # the suite's compile setting: the README's commands as written
        env.pop(k, None)
    return work, env


def _suite_compiled(cmd: str, env: dict, full_length: bool) -> dict:
    """The environment a command runs in: that of a command the test shortens (the
    benchmark, a run on a scene other than the quickstart), unless at full length, with the
    suite's compile settings put back (see the module docstring)."""
    if full_length or prepared(cmd) == cmd:
        return env
    return dict(env, **{k: os.environ[k] for k in suite_only_env() if k in os.environ})


def _run(cmd: str, work: Path, env: dict, timeout: float) -> None:
    p = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], cwd=work, env=env,
                       capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, (f"README command failed (exit {p.returncode}): {cmd}\n"
                               f"stdout:\n{p.stdout[-3000:]}\nstderr:\n{p.stderr[-3000:]}")


def run_readme(tmp: Path, run_slow_verbs: bool, full_length: bool,
               timeout: float = 900) -> Path:
    """Run the README's commands twice (see the module docstring); returns the folder."""
    from tpd_taichi.cli import build_parser

    work, env = _workspace(tmp)
    cmds = commands()
    assert cmds, "no commands found in README.md"
    for n_pass in (1, 2):
        seen = set()
        for cmd in cmds:
            if cmd in seen or re.match(r"python -m pytest\b", cmd):
                continue
            seen.add(cmd)
            w = _words(cmd)
            if w[0] == "tpd" and w[1] in SLOW_VERBS and not run_slow_verbs:
                build_parser().parse_args(w[1:])          # valid arguments, not run
                continue
            _run(cmd if full_length else prepared(cmd), work,
                 _suite_compiled(cmd, env, full_length), timeout)
        if n_pass == 1:
            for k, body in enumerate(blocks("python")):
                (work / f"readme_block_{k}.py").write_text(body)
                _run(f"python readme_block_{k}.py", work, env, timeout)
            for k, body in enumerate(blocks("toml")):
                (work / f"readme_block_{k}.toml").write_text(body)
                _run(f"tpd validate readme_block_{k}.toml", work, env, timeout)
    return work


def _figures_module():
    spec = importlib.util.spec_from_file_location("readme_figures",
                                                  ROOT / "bench" / "readme_figures.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e-?\d+)?")


def assert_same_figures(name: str, readme: str, fresh: str, rel: float = 0.01) -> None:
    """The same words, and numbers within ``rel`` of each other."""
    a, b = " ".join(readme.split()), " ".join(fresh.split())
    assert NUMBER.sub("#", a) == NUMBER.sub("#", b), \
        f"block {name}: the text differs\nREADME: {a}\nnow:    {b}"
    for x, y in zip(NUMBER.findall(a), NUMBER.findall(b)):
        assert float(x) == pytest.approx(float(y), rel=rel, abs=1e-300), \
            (f"block {name}: README says {x}, the run gives {y}; regenerate with "
             "python bench/readme_figures.py --write")


# ---------------------------------------------------------------- the mechanism itself
def test_commands_and_the_cap_rule():
    text = ("```bash\nsetup\n```\n```bash\ntpd run --force   # quick\n# a comment\n"
            "tpd run scenes/paper_bed.toml \\\n  --force\n```\n```text\ntpd run RUN\n```\n")
    assert commands(text) == ["tpd run --force   # quick", "tpd run scenes/paper_bed.toml --force"]
    assert prepared("tpd run --force   # quick") == "tpd run --force   # quick"
    assert prepared("tpd run scenes/quickstart.toml -o outputs/x --force") == \
        "tpd run scenes/quickstart.toml -o outputs/x --force"
    assert prepared("tpd run scenes/paper_bed.toml --force  # 8 min") == \
        "tpd run scenes/paper_bed.toml --force --max-steps 50"
    assert prepared("tpd run scenes/paper_bed.toml --max-steps 100 --no-output") == \
        "tpd run scenes/paper_bed.toml --max-steps 100 --no-output"
    assert prepared("tpd info outputs/paper_bed/run.h5") == "tpd info outputs/paper_bed/run.h5"
    assert prepared("python bench/vs_lammps.py --dim 3 --sizes 20000 100000") == \
        "python bench/vs_lammps.py --dim 3 --sizes 20000 100000 --sizes 2000 --steps 100"
    # the suite's compile settings come back for the shortened commands only (the benchmark,
    # runs on other scenes than the quickstart, whose figures the test checks), not at full
    # length
    env = {"PATH": "/bin"}
    suite = {k: os.environ[k] for k in suite_only_env() if k in os.environ}
    assert _suite_compiled("python bench/vs_lammps.py --dim 3", env, False) == dict(env, **suite)
    assert _suite_compiled("python bench/vs_lammps.py --dim 3", env, True) == env
    assert _suite_compiled("tpd run scenes/paper_bed.toml --force", env, False) == \
        dict(env, **suite)
    assert _suite_compiled("tpd run scenes/paper_bed.toml --force", env, True) == env
    assert _suite_compiled("tpd run --force", env, False) == env
    assert _suite_compiled("tpd run scenes/quickstart.toml -o x --force", env, False) == env


def test_runnable_blocks_have_no_placeholders():
    """No RUN.h5, SCENE, DIR and the like in a runnable block (they belong in ```text)."""
    for cmd in commands():
        for word in _words(cmd):
            assert not re.fullmatch(r"[A-Z][A-Z_.0-9]*(\.h5|\.toml|\.mp4)?", word) \
                and not re.search(r"\[|\.\.\.", word), f"placeholder {word!r} in: {cmd}"


# ---------------------------------------------------------------- the commands
def test_readme_commands(tmp_path):
    work = run_readme(tmp_path, run_slow_verbs=False, full_length=False)
    figures = _figures_module()
    readme = figures.blocks_in(README.read_text())
    fresh = figures.compute(work, only=["quickstart-fit"])
    assert set(fresh) == {"quickstart-fit"}
    assert_same_figures("quickstart-fit", readme["quickstart-fit"], fresh["quickstart-fit"])


@pytest.mark.slow
def test_readme_commands_with_sweeps(tmp_path):
    run_readme(tmp_path, run_slow_verbs=True, full_length=False)


@pytest.mark.slow
def test_readme_commands_full_length(tmp_path):
    work = run_readme(tmp_path, run_slow_verbs=True, full_length=True, timeout=4 * 3600)
    figures = _figures_module()
    readme = figures.blocks_in(README.read_text())
    fresh = figures.compute(work)
    assert set(fresh) == set(figures.BLOCKS)
    for name, body in fresh.items():
        assert_same_figures(name, readme[name], body)
