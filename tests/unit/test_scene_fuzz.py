"""Scene values of the wrong type never crash: every key path of a few valid scenes (tables,
list items, names) is replaced by values of every wrong kind, and each case either validates
(and builds its bed) or raises SceneError, never another exception. Pure Python, no Taichi."""

import copy

import pytest

import tpd_taichi
from tpd_taichi import SceneError
from tpd_taichi.builder import build_bed

from conftest import make_scene, write_particles

#: what each key path is replaced by (NaN and infinities are not TOML, so not here)
BAD_VALUES = [[1.0, 2.0], [], {"a": 1}, "x", "a\x00b", 10 ** 400, -10 ** 400, 2 ** 40, -1,
              -1.5, True, False, 0, None, 1e308]
#: non-string or odd names for tables keyed by name (materials, walls, sweep.set)
BAD_NAMES = [7, None, (1, 2), "", "a b", "a/b", "x" * 300]


def _random_scene():
    return make_scene({"particles.generate": {"kind": "random", "count": 10,
                                              "fill_height": 0.02},
                       "box": {"width": 0.03, "height": 0.04}})


def _rich_scene():
    """power conductance, a piston with a load, several stages and a [sweep] table."""
    d = make_scene({"contact.conductance": "power", "contact.power_C": 1e-3,
                    "contact.power_N": 0.5, "walls.top": {"mechanics": "piston",
                                                          "load_kg": 2.0},
                    "walls.left": {"material": "steel"},
                    "neighbors": {"skin": 0.3, "capacity": 16},
                    "time": {"dt_mech": 1e-7, "force": False},
                    "output": {"directory": "outputs", "contacts": True},
                    "precision": {"mechanics": "f64"},
                    "sweep": {"seeds": 2, "set": {"walls.top.load_kg": [1, 3],
                                                  "seed": [0, 1]}}})
    d["stages"] = [{"kind": "pack", "max_time": 0.01, "damping": 100.0, "series_every": 50},
                   {"kind": "load", "tolerance": 0.02, "ke_threshold": 1e-9},
                   {"name": "h1", "kind": "heat", "mechanics": "frozen", "duration": 10.0,
                    "integrator": "rkl2", "dt_growth": 1.5, "dt_max": 1.0, "frames": 3},
                   {"name": "h2", "kind": "heat", "mechanics": "coupled", "duration": 1e-5}]
    return d


def _paths(node, path=()):
    """Every key path into a nested dict/list (the node itself included)."""
    yield path
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, path + (i,))


def _tables(node, path=()):
    """The paths of every dict keyed by names (or keys)."""
    if isinstance(node, dict):
        yield path
        for k, v in node.items():
            yield from _tables(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _tables(v, path + (i,))


def _get(d, path):
    for p in path:
        d = d[p]
    return d


def _check(d, label):
    """None when the case validates (and builds) or raises a proper SceneError; else why."""
    try:
        sc = tpd_taichi.Scene.from_dict(d)
        build_bed(sc)
    except SceneError as e:
        if not e.problems or not all(isinstance(p, str) and p for p in e.problems):
            return f"{label}: SceneError without messages"
    except Exception as e:  # noqa: BLE001 - the point of the test
        return f"{label}: {type(e).__name__}: {str(e)[:200]}"
    return None


def _cases(base):
    for path in _paths(base):
        if not path:
            continue
        for bad in BAD_VALUES:
            d = copy.deepcopy(base)
            _get(d, path[:-1])[path[-1]] = copy.deepcopy(bad)
            yield d, f"{'.'.join(map(str, path))} = {bad!r}"[:200]
    for path in _tables(base):
        t = _get(base, path)
        for k in list(t):
            for name in BAD_NAMES:
                d = copy.deepcopy(base)
                tt = _get(d, path)
                tt[name] = tt.pop(k)
                yield d, f"{'.'.join(map(str, path))}: key {k!r} renamed {name!r}"[:200]


@pytest.mark.parametrize("which", ["hex", "random", "rich", "file"])
def test_every_key_with_every_wrong_value(which, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TPD_MEMORY_LIMIT", str(4 << 30))
    if which == "file":
        write_particles(tmp_path / "p.csv", [[0.005, 0.005], [0.015, 0.005]], [1e-3, 1e-3])
        base = make_scene({"particles.generate": {"kind": "file", "file": "p.csv"},
                           "box": {"width": 0.02, "height": 0.02}})
    else:
        base = {"hex": make_scene, "random": _random_scene, "rich": _rich_scene}[which]()
    tpd_taichi.Scene.from_dict(base)          # the base scene itself is valid
    n, crashes = 0, []
    for d, label in _cases(base):
        why = _check(d, label)
        if why:
            crashes.append(why)
        n += 1
    assert n > 200
    assert not crashes, f"{len(crashes)} of {n} cases crashed:\n" + "\n".join(crashes[:60])


@pytest.mark.parametrize("dotted", ["seed.x", "walls.bottom.temperature.x", "stages.kind",
                                    "materials.steel.density.x"])
def test_replace_through_a_value_is_a_scene_error(dotted):
    """Scene.replace (and tpd sweep --set) with a dotted key that runs through a value."""
    sc = tpd_taichi.Scene.from_dict(make_scene())
    with pytest.raises(SceneError) as ei:
        sc.replace(**{dotted: 1.0})
    (msg,) = ei.value.problems
    assert msg.startswith(f"{dotted}: ") and "is not a table" in msg
