"""Stage progress on stderr: what a pack or load stage still lacks, how far a heat stage is.

Two kinds of stage report progress differently:

* ``count`` (heat stages): the steps or the simulated seconds against a known total, as a
  tqdm bar with its rate and time estimate.
* ``converge`` (pack and load stages): these end when their criteria are met, not at a known
  step, so the step cap (``max_time / dt``) says nothing about when they end. Each criterion
  is reported as a ratio to its threshold (converged below 1): the kinetic energy per
  particle to ``ke_threshold``, the force balance of the walls to ``tolerance`` and, while
  loading, the piston force error to ``tolerance``. The bar's position is the progress of the
  slowest criterion on a log scale, from the largest ratio seen (0 %) to the threshold
  (100 %); it can move back when the bed is stirred up again. The words say the rest:
  ``kinetic energy 3.1x the threshold, force balance 0.14 of the tolerance``.

On a terminal both are tqdm bars. When stderr is not a terminal (a log file, a pipe, a CI
job) there is no bar and no carriage return: a plain line every ``every`` seconds (default
10 s; the environment variable ``TPD_PROGRESS_EVERY`` overrides it) and one when the stage
ends.
"""

from __future__ import annotations

import math
import os
import sys
import time

EVERY_ENV = "TPD_PROGRESS_EVERY"
#: criterion name -> (words, what its ratio is relative to)
CRITERIA = {"ke": ("kinetic energy", "the threshold"),
            "balance": ("force balance", "the tolerance"),
            "piston": ("piston force error", "the tolerance")}  # shown with the force


def _is_tty(f) -> bool:
    try:
        return bool(f.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False


def _num(r: float) -> str:
    """A ratio, short: 0.14, 3.1, 120, 2.3e5."""
    if not math.isfinite(r) or r < 10:
        return f"{r:.2g}"
    if r < 1e4:
        return f"{r:.0f}"
    m, e = f"{r:.1e}".split("e")
    return f"{m}e{int(e)}"


def ratio_of(r: float, ref: str) -> str:
    """``3.1x the threshold`` (r >= 1) or ``0.14 of the tolerance`` (r < 1)."""
    return f"{_num(r)}x {ref}" if r >= 1 else f"{_num(r)} of {ref}"


def ratio_words(name: str, r: float) -> str:
    """``kinetic energy 3.1x the threshold`` (r >= 1) or ``force balance 0.14 of the
    tolerance`` (r < 1)."""
    words, ref = CRITERIA[name]
    return f"{words} {ratio_of(r, ref)}"


def _clock(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    return f"{m}:{s:02d}" if m < 60 else f"{m // 60}:{m % 60:02d}:{s:02d}"


class _Text:
    """Words for tqdm's {postfix} field, shown as they are."""

    def __init__(self, text: str):
        self.text = text

    def __format__(self, spec: str) -> str:
        return format(self.text, spec)


class StageProgress:
    """Progress of one stage (see the module docstring).

    Args:
        name: the stage name (the bar's label).
        total: count: the total (steps or s); converge: the step cap (shown, not a target).
        unit: count: "step" or "s".
        kind: "count" or "converge".
        file: where to write (default sys.stderr).
        every: seconds between plain lines when ``file`` is not a terminal (default 10, or
            ``TPD_PROGRESS_EVERY``).
        tty: force the terminal (True) or plain-line (False) form; default: ``file.isatty()``.
    """

    def __init__(self, name: str, total: float, unit: str = "step", kind: str = "count",
                 file=None, every: float | None = None, tty: bool | None = None):
        self.name, self.total, self.unit, self.kind = name, total, unit, kind
        self.file = file if file is not None else sys.stderr
        if every is None:
            try:
                every = float(os.environ.get(EVERY_ENV, "10"))
            except ValueError:
                every = 10.0
        self.every = every
        self.tty = _is_tty(self.file) if tty is None else tty
        self.n = 0.0                # steps (converge) or the counted total (count)
        self.ratios: dict[str, float] = {}
        self.worst: dict[str, float] = {}   # the largest ratio seen per criterion
        self.piston_ratio: float | None = None
        self.postfix = ""
        self.t0 = self._t_line = self._t_bar = time.perf_counter()
        self._bar = None
        self._closed = False
        if self.tty:
            from tqdm import tqdm

            label = f"{name:<8s}"
            if kind == "converge":
                self._bar = tqdm(total=100, desc=label, file=self.file, dynamic_ncols=True,
                                 mininterval=0.5, bar_format="{desc}: {percentage:3.0f}%|"
                                 "{bar:16}| {postfix} [{elapsed}]")
            else:
                self._bar = tqdm(total=total, desc=label, unit=unit, file=self.file,
                                 dynamic_ncols=True, mininterval=0.5)

    # ------------------------------------------------------------------ the stage loops' calls
    def update(self, n: float) -> None:
        """count: n more steps (or seconds); converge: n more steps."""
        self.n += n
        if self._bar is not None and self.kind == "count":
            self._bar.update(n)
        self._maybe_show()

    def set_postfix_str(self, s: str, refresh: bool = False) -> None:
        """Extra words after the bar (count stages, e.g. the adaptive step)."""
        self.postfix = s
        if self._bar is not None and self.kind == "count":
            self._bar.set_postfix_str(s, refresh=refresh)

    def criteria(self, ke: float, balance: float | None = None, piston: float | None = None,
                 piston_ratio: float | None = None) -> None:
        """converge: the criteria's ratios to their thresholds (converged below 1); None for a
        criterion that does not apply. ``piston_ratio``: piston force / target, shown."""
        self.ratios = {k: float(v) for k, v in (("ke", ke), ("balance", balance),
                                                ("piston", piston)) if v is not None}
        for k, v in self.ratios.items():
            if math.isfinite(v):
                self.worst[k] = max(self.worst.get(k, v), v)
        self.piston_ratio = piston_ratio

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            if self.kind == "converge":
                self._show_bar()
            self._bar.close()
        else:
            self._line(end=True)

    # ------------------------------------------------------------------ what is shown
    def fraction(self) -> float:
        """Progress in [0, 1]: count: done / total; converge: the slowest criterion on a log
        scale from its largest ratio seen to 1 (1 = every criterion met)."""
        if self.kind == "count":
            return min(self.n / self.total, 1.0) if self.total else 1.0
        if not self.ratios:
            return 0.0
        out = 1.0
        for k, r in self.ratios.items():
            if not math.isfinite(r):
                return 0.0
            if r >= 1.0:
                w = self.worst.get(k, r)
                out = min(out, 1.0 - math.log(r) / math.log(w) if w > 1.0 else 0.0)
        return max(out, 0.0)

    def words(self) -> str:
        """converge: the criteria in words, the piston force and the steps against the cap."""
        parts = [ratio_words(k, r) for k, r in self.ratios.items() if k != "piston"]
        if "piston" in self.ratios:
            force = f"piston force {self.piston_ratio:.4f} of the target, " \
                if self.piston_ratio is not None else ""
            parts.insert(0, f"{force}error {ratio_of(self.ratios['piston'], 'the tolerance')}")
        parts.append(f"step {int(self.n)} of at most {int(self.total)}")
        return ", ".join(parts)

    def _maybe_show(self) -> None:
        now = time.perf_counter()
        if self._bar is not None:
            if self.kind == "converge" and now - self._t_bar >= 0.5:
                self._show_bar()
        elif now - self._t_line >= self.every:
            self._line()

    def _show_bar(self) -> None:
        self._t_bar = time.perf_counter()
        self._bar.n = round(100.0 * self.fraction(), 1)
        self._bar.postfix = _Text(self.words())  # as it is (a str would get a ", " prefix)
        self._bar.refresh()

    def _line(self, end: bool = False) -> None:
        now = time.perf_counter()
        self._t_line = now
        el = now - self.t0
        if self.kind == "converge":
            what = self.words() if self.ratios else f"step {int(self.n)}"
            text = f"{what}; {_clock(el)} elapsed"
        else:
            f = self.fraction()
            unit = "s simulated" if self.unit == "s" else "steps"
            text = f"{100 * f:.0f} % ({self.n:.6g} of {self.total:.6g} {unit}), {_clock(el)} " \
                   "elapsed"
            if 0 < f < 1 and not end:
                text += f", about {_clock(el * (1 - f) / f)} left"
            if self.postfix:
                text += f", {self.postfix}"
        print(f"{self.name:<8s}: {'done: ' if end else ''}{text}", file=self.file, flush=True)
