"""Stage progress: pack and load report their convergence criteria (the bar's position is the
slowest criterion's progress on a log scale, not the step cap), heat stages their share of the
total; without a terminal, plain periodic lines and no carriage returns."""

import io

import pytest

from tpd_taichi.progress import StageProgress, ratio_words


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_criteria_in_words():
    assert ratio_words("ke", 3.14) == "kinetic energy 3.1x the threshold"
    assert ratio_words("balance", 0.14) == "force balance 0.14 of the tolerance"
    assert ratio_words("ke", 120.4) == "kinetic energy 120x the threshold"
    assert ratio_words("ke", 2.26e5) == "kinetic energy 2.3e5x the threshold"


def test_converge_fraction_is_the_slowest_criterion_on_a_log_scale():
    p = StageProgress("pack", 583901, kind="converge", file=io.StringIO(), tty=False)
    p.criteria(1e4, 10.0)                       # the largest ratios seen: 0 %
    assert p.fraction() == 0.0
    p.criteria(1e2, 0.5)                        # ke half-way in log, balance met
    assert p.fraction() == pytest.approx(0.5)
    p.criteria(1e3, 1e3)                        # balance worse than ever: back to 0 %
    assert p.fraction() == pytest.approx(0.0)
    p.criteria(0.9, 0.2)
    assert p.fraction() == 1.0


def test_without_a_terminal_plain_lines_at_intervals_and_at_the_end():
    f = io.StringIO()
    p = StageProgress("load", 291951, kind="converge", file=f, every=0.0)
    assert not p.tty                            # a StringIO is not a terminal
    p.criteria(3.1, 0.14, 25.0, 0.75)
    p.update(100)
    p.criteria(0.5, 0.1, 0.2, 0.998)
    p.update(100)
    p.close()
    text = f.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 3 and lines[-1].startswith("load    : done: ")
    assert lines[0].startswith("load    : piston force 0.7500 of the target, error 25x the "
                               "tolerance, kinetic energy 3.1x the threshold, force balance "
                               "0.14 of the tolerance, step 100 of at most 291951")
    quiet = io.StringIO()
    p = StageProgress("pack", 1000, kind="converge", file=quiet, every=3600.0)
    for _ in range(50):
        p.criteria(10.0, 2.0)
        p.update(10)
    p.close()
    assert len(quiet.getvalue().splitlines()) == 1  # only the end within the interval


def test_count_lines_give_the_share_and_the_time_left():
    f = io.StringIO()
    p = StageProgress("heat", 20000.0, unit="s", file=f, every=0.0)
    p.update(5000.0)
    p.close()
    first, last = f.getvalue().splitlines()
    assert first.startswith("heat    : 25 % (5000 of 20000 s simulated)") and "left" in first
    assert last.startswith("heat    : done: 25 %")


def test_on_a_terminal_the_bar_position_is_the_convergence():
    f = _Tty()
    p = StageProgress("pack", 583901, kind="converge", file=f)
    assert p.tty
    p.criteria(1e4, 10.0)
    p.update(100)
    p.criteria(1e2, 0.5)
    p.update(100)
    p.close()
    text = f.getvalue()
    assert " 50%|" in text and "kinetic energy 100x the threshold" in text
    assert "583901" not in text.split("|")[0]   # the cap is not the bar's total
