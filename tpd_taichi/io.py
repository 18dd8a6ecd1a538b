"""HDF5 run files: one per run, written as the run goes and flushed at every frame.

Layout (all SI units; documented in the README section "Run file layout"):

``/`` attributes
    ``format`` ("tpd-run 1"), ``tpd_version``, ``taichi_version``, ``arch``, ``scene_name``,
    ``n_particles``, ``dimension``, ``status`` ("running", "complete", "failed: ..."),
    ``created`` (ISO time), ``wall_names`` ("left right bottom top").
``/scene``
    the resolved scene (TOML text, defaults filled in).
``/particles``
    ``r`` (N,) m, ``m`` (N,) kg, ``C`` (N,) J/K heat capacity, ``material`` (N,) index, and
    the attribute ``materials`` (names).
``/checks``
    attributes: time steps and stability figures (dt_mech, dt_rayleigh, dt_heat, heat limit,
    Eq. 7 ratio, max Biot number, ...), written when known.
``/stages/<name>``
    attributes: kind, t_start, t_end, steps, converged, reason, wall_time.
``/frames/<00000>``
    attributes time (s), heat_time (s), stage, step; datasets ``x`` (N,2) m, ``T`` (N,) K,
    optionally ``v`` (N,2) m/s and ``omega`` (N,) rad/s; ``walls`` (4,) wall positions (x of
    left/right, y of bottom/top, m); groups ``contacts`` (``i, j, fn, ft, H, a, q``: pairs
    i < j, q from j into i) and ``wall_contacts`` (``i, wall, fn, a, H, q``: q from the wall
    into the particle).
``/series``
    one row per sample: ``time`` s, ``stage`` (index into the attribute ``stages``), ``step``,
    ``ke`` J (kinetic energy), ``heat_stored`` J (sum C_i T_i), ``piston_y`` m,
    ``piston_force`` N (force of the bed on the top wall), ``wall_force`` (4,2) N (force of each
    wall on the bed), ``wall_q`` (4,) W and ``wall_energy`` (4,) J (heat from each wall into
    the bed, instantaneous and integrated).
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

import h5py
import numpy as np

FORMAT = "tpd-run 1"
SERIES_FIELDS = {"time": (), "stage": (), "step": (), "ke": (), "heat_stored": (),
                 "piston_y": (), "piston_force": (), "wall_force": (4, 2), "wall_q": (4,),
                 "wall_energy": (4,)}


class RunWriter:
    """Writes one run file. Refuses to replace an existing file unless ``force``.

    Raises:
        FileExistsError: the file exists and force is False.
        OSError: the folder cannot be created or written.
    """

    def __init__(self, path: str | Path, force: bool = False):
        self.path = Path(path)
        if self.path.exists() and not force:
            raise FileExistsError(f"{self.path} exists; pass --force (force=True) to overwrite it")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.f = h5py.File(self.path, "w")
        self.f.attrs["format"] = FORMAT
        self.f.attrs["status"] = "running"
        self.f.attrs["created"] = _dt.datetime.now().isoformat(timespec="seconds")
        self.f.attrs["wall_names"] = "left right bottom top"
        self.frames = self.f.create_group("frames")
        self.stages = self.f.create_group("stages")
        self.checks = self.f.create_group("checks")
        self.series = self.f.create_group("series")
        for name, shape in SERIES_FIELDS.items():
            self.series.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape),
                                       dtype=np.int64 if name in ("stage", "step") else np.float64,
                                       chunks=(1024, *shape))
        self._rows: list[dict] = []
        self.nframes = 0

    def write_header(self, meta: dict, scene_toml: str, particles: dict, stage_names) -> None:
        for k, v in meta.items():
            self.f.attrs[k] = v
        self.f.create_dataset("scene", data=scene_toml)
        g = self.f.create_group("particles")
        for k, v in particles.items():
            if k == "materials":
                g.attrs["materials"] = " ".join(v)
            else:
                g.create_dataset(k, data=v)
        self.series.attrs["stages"] = " ".join(stage_names)
        self.f.flush()

    def set_checks(self, values: dict) -> None:
        for k, v in values.items():
            if v is not None:
                self.checks.attrs[k] = v

    def stage(self, name: str, info: dict) -> None:
        g = self.stages.require_group(name)
        for k, v in info.items():
            if v is not None:
                g.attrs[k] = v
        self.f.flush()

    def sample(self, row: dict) -> None:
        self._rows.append(row)
        if len(self._rows) >= 4096:
            self._flush_series()

    def _flush_series(self) -> None:
        if not self._rows:
            return
        n = len(self._rows)
        for name in SERIES_FIELDS:
            ds = self.series[name]
            old = ds.shape[0]
            ds.resize(old + n, axis=0)
            ds[old:] = np.array([r[name] for r in self._rows])
        self._rows.clear()

    def frame(self, attrs: dict, data: dict, contacts: dict | None, wall_contacts: dict | None):
        g = self.frames.create_group(f"{self.nframes:05d}")
        for k, v in attrs.items():
            g.attrs[k] = v
        for k, v in data.items():
            g.create_dataset(k, data=v)
        for gname, d in (("contacts", contacts), ("wall_contacts", wall_contacts)):
            if d is not None:
                sub = g.create_group(gname)
                for k, v in d.items():
                    sub.create_dataset(k, data=v)
        self.nframes += 1
        self._flush_series()
        self.f.flush()

    def close(self, status: str) -> None:
        if self.f is None:
            return
        self._flush_series()
        self.f.attrs["status"] = status
        self.f.close()
        self.f = None


def read_frame(path: str | Path, index: int = -1) -> dict:
    """One frame of a run file as a dict of NumPy arrays (x, T, r, contacts, ...)."""
    with h5py.File(path, "r") as f:
        names = sorted(f["frames"].keys())
        if not names:
            raise ValueError(f"{path}: no frames")
        g = f["frames"][names[index]]
        out = {k: np.asarray(v) for k, v in g.items() if isinstance(v, h5py.Dataset)}
        out.update({k: g.attrs[k] for k in g.attrs})
        out["r"] = np.asarray(f["particles/r"])
        for sub in ("contacts", "wall_contacts"):
            if sub in g:
                out[sub] = {k: np.asarray(v) for k, v in g[sub].items()}
        return out


def frame_count(path: str | Path) -> int:
    """Number of frames in a run file."""
    with h5py.File(path, "r") as f:
        return len(f["frames"])


def run_context(path: str | Path) -> dict:
    """What a renderer needs beyond a frame: ``box`` (W, H) m (from the first frame's walls) and
    ``T_range``, the scene's temperature range (coldest and hottest of the initial and the
    fixed-wall temperatures, K)."""
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover
        import tomli as tomllib
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != FORMAT:
            raise ValueError(f"{path}: not a tpd run file (format {f.attrs.get('format')!r})")
        text = f["scene"][()]
        names = sorted(f["frames"].keys())
        if not names:
            raise ValueError(f"{path}: the run file has no frames")
        T0 = np.asarray(f["frames"][names[0]]["T"])
        walls = np.asarray(f["frames"][names[0]]["walls"])
    d = tomllib.loads(text.decode() if isinstance(text, bytes) else str(text))
    temps = [w["temperature"] for w in d.get("walls", {}).values()
             if w.get("thermal") == "fixed" and "temperature" in w]
    if len(T0):
        temps += [float(T0.min()), float(T0.max())]
    return {"box": (float(walls[1]), float(walls[3])),
            "T_range": (min(temps), max(temps)) if temps else None, "scene": d}


def info(path: str | Path) -> str:
    """A human summary of a run file."""
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != FORMAT:
            raise ValueError(f"{path}: not a tpd run file (format attribute "
                             f"{f.attrs.get('format')!r}, expected {FORMAT!r})")
        a = f.attrs
        lines = [f"{path}", f"  scene      {a.get('scene_name')}  ({a.get('n_particles')} "
                 f"particles, dimension {a.get('dimension')})",
                 f"  status     {a.get('status')}",
                 f"  versions   tpd {a.get('tpd_version')}, taichi {a.get('taichi_version')}, "
                 f"arch {a.get('arch')}",
                 f"  frames     {len(f['frames'])}",
                 f"  series     {f['series/time'].shape[0]} samples"]
        for name, g in sorted(f["stages"].items(), key=lambda kv: kv[1].attrs.get("t_start", 0)):
            s = g.attrs
            lines.append(f"  stage {name:<10s} {s.get('kind')}: t = {s.get('t_start', 0):.6g} .. "
                         f"{s.get('t_end', float('nan')):.6g} s, {s.get('steps')} steps, "
                         f"{s.get('reason', '')}")
        if len(f["checks"].attrs):
            lines.append("  checks")
            for k, v in f["checks"].attrs.items():
                lines.append(f"    {k:<22s} {v:.6g}" if isinstance(v, (float, np.floating))
                             else f"    {k:<22s} {v}")
        return "\n".join(lines)
