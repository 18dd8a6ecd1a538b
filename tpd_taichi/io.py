"""HDF5 run files: one per run, written as the run goes and flushed at every frame, to
``<run>.part`` and moved onto the run file when closed (see :class:`RunWriter`).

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
    left/right, y of bottom/top, m); groups ``contacts`` (``i, j, fn, fd, ft, xi, a, H, q``:
    pairs i < j, fn the elastic normal force, fd the dashpot, ft the tangential force N, xi the
    spring m, q from j into i) and ``wall_contacts`` (``i, wall, fn, fd, ft, xi, a, H, q``: q
    from the wall into the particle).
``/checkpoint/slot0``, ``slot1``
    the two newest full-state checkpoints, written in turn (attributes ``seq``, ``valid``,
    ``meta`` as JSON); see :meth:`RunWriter.checkpoint` and ``Simulation.resume``.
``/series``
    one row per sample: ``time`` s, ``stage`` (index into the attribute ``stages``), ``step``,
    ``ke`` J (kinetic energy), ``heat_stored`` J (sum C_i T_i), ``piston_y`` m,
    ``piston_force`` N (force of the bed on the top wall), ``wall_force`` (4,2) N (force of each
    wall on the bed), ``wall_q`` (4,) W and ``wall_energy`` (4,) J (heat from each wall into
    the bed, instantaneous and integrated).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import shutil
import socket
from pathlib import Path

import h5py
import numpy as np

FORMAT = "tpd-run 1"
SERIES_FIELDS = {"time": (), "stage": (), "step": (), "ke": (), "heat_stored": (),
                 "piston_y": (), "piston_force": (), "wall_force": (4, 2), "wall_q": (4,),
                 "wall_energy": (4,)}


def series_fields(dim: int = 2) -> dict:
    """The /series datasets and their row shapes for a box in dim dimensions (2 dim walls)."""
    nw = 2 * dim
    return dict(SERIES_FIELDS, wall_force=(nw, dim), wall_q=(nw,), wall_energy=(nw,))


class RunWriteError(OSError):
    """The run file could not be written (disk full, quota, I/O error). The message names the
    file and the error; what was flushed before stays readable."""


class RunLockedError(FileExistsError):
    """Another live process is writing a run into the same file (its lock file names it)."""


def part_path(path: str | Path) -> Path:
    """The file a run is written to until it is closed: ``<run>.part`` beside the run file."""
    p = Path(path)
    return p.with_name(p.name + ".part")


def lock_path(path: str | Path) -> Path:
    """The lock file of a run (JSON: pid, host, started), held while a process writes it."""
    p = Path(path)
    return p.with_name(p.name + ".lock")


def _json_default(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON: {type(v).__name__}")


def _alive(info: dict) -> bool:
    """Whether the process that wrote a lock still runs (a lock from another host counts as
    alive: it cannot be checked from here)."""
    if info.get("host") != socket.gethostname():
        return True
    try:
        os.kill(int(info["pid"]), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, KeyError, ValueError, TypeError):
        return True
    return True


class RunWriter:
    """Writes one run file safely.

    The run is written to ``<path>.part`` in the target folder and moved onto ``path``
    atomically (``os.replace``) when it is closed, whatever the final status (complete,
    interrupted, failed): an existing run file is only ever replaced by a whole, closed one,
    and a reader that holds the old file open keeps reading the old one. A lock file
    ``<path>.lock`` (pid, host, start time) keeps a second process out of the same file while
    the first runs; a lock left by a dead process is taken over. A small reserve file beside
    the run is freed when a write fails, so that a full disk still leaves room to close the
    file with status "failed" and every frame flushed before stays readable.

    Args:
        path: the run file (``run.h5``).
        force: replace an existing run file (and discard an unfinished ``.part``).
        resume_from: continue the run stored in this file (its ``.part`` or a closed run file):
            the file is reopened (copied first when it is not ``path``'s own ``.part``) and
            truncated to its last checkpoint by :meth:`truncate`.

    Raises:
        FileExistsError: the file exists and force is False; RunLockedError: another process
        writes it; RunWriteError / OSError: the folder cannot be created or written.
    """

    RESERVE_BYTES = 1 << 20   # kept free beside the run until it is closed
    MARGIN_BYTES = 256 << 10  # free space a write must leave (HDF5 metadata, object headers)

    def __init__(self, path: str | Path, force: bool = False,
                 resume_from: str | Path | None = None, dim: int = 2):
        self.path = Path(path)
        self.dim = dim
        self.fields = series_fields(dim)
        self.part = part_path(self.path)
        self._reserve_path = self.path.with_name(self.path.name + ".reserve")
        self._lock: Path | None = None
        self.f = None
        self.failed: str | None = None
        self._rows: list[dict] = []
        self.nframes = 0
        src = Path(resume_from) if resume_from is not None else None
        same = src is not None and src.resolve() in (self.path.resolve(), self.part.resolve())
        if self.path.exists() and not force and not same:
            raise FileExistsError(f"{self.path} exists; pass --force (force=True) to overwrite it")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._acquire_lock()
        try:
            if src is None and self.part.exists() and not force:
                raise FileExistsError(
                    f"{self.part} holds an unfinished run (its process was killed?): "
                    f"`tpd resume {self.path}` continues it; pass --force to discard it")
            self._reserve()
            if src is None:
                self._create()
            else:
                if src.resolve() != self.part.resolve():
                    with self._writing(f"a copy of {src}"):
                        shutil.copyfile(src, self.part)
                with self._writing("the reopened run"):
                    self.f = h5py.File(self.part, "r+")
                    self.frames, self.stages = self.f["frames"], self.f["stages"]
                    self.checks, self.series = self.f["checks"], self.f["series"]
                    self.nframes = len(self.frames)
        except BaseException:
            if self.f is not None:
                with contextlib.suppress(Exception):
                    self.f.close()
                self.f = None
            self._free_reserve()
            self._release()
            raise

    # -------------------------------------------------------------- safety
    def _acquire_lock(self) -> None:
        lp = lock_path(self.path)
        info = dict(pid=os.getpid(), host=socket.gethostname(),
                    started=_dt.datetime.now().isoformat(timespec="seconds"))
        for _ in range(3):
            try:
                fd = os.open(lp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    other = json.loads(lp.read_text() or "{}")
                except (OSError, ValueError):
                    other = {}
                if other and _alive(other):
                    raise RunLockedError(
                        f"{self.path}: another run is writing it (pid {other.get('pid')} on "
                        f"{other.get('host')}, started {other.get('started')}; lock file {lp}); "
                        "wait for it to end or choose another folder with -o") from None
                with contextlib.suppress(FileNotFoundError):
                    lp.unlink()  # stale: the process that held it is gone
                continue
            with os.fdopen(fd, "w") as fh:
                json.dump(info, fh)
            self._lock = lp
            return
        raise RunLockedError(f"{self.path}: could not take the lock {lp}")

    def _release(self) -> None:
        if self._lock is not None:
            with contextlib.suppress(OSError):
                self._lock.unlink()
            self._lock = None

    def _reserve(self) -> None:
        try:
            with open(self._reserve_path, "wb") as fh:
                fh.write(b"\0" * self.RESERVE_BYTES)
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as e:
            self._free_reserve()
            raise RunWriteError(f"cannot write in {self.path.parent}: {e}") from None

    def _free_reserve(self) -> None:
        with contextlib.suppress(OSError):
            self._reserve_path.unlink()

    @contextlib.contextmanager
    def _writing(self, what: str, nbytes: int = 0):
        """Guard one write of about ``nbytes`` bytes.

        A write that would not fit the free space of the device is refused before HDF5 sees
        it (a failed HDF5 write leaves its library state unusable, so a full disk is caught
        here, not after). Any other failure becomes RunWriteError naming the file; after one,
        the file takes no further writes."""
        if self.failed:
            raise RunWriteError(self.failed)
        if nbytes:
            try:
                free = shutil.disk_usage(self.part.parent).free
            except OSError:
                free = None
            need = int(1.5 * nbytes) + self.MARGIN_BYTES
            if free is not None and free < need:
                self.failed = (f"could not write {what} to {self.path}: no space left on the "
                               f"device ({free} bytes free, about {need} needed)")
                self._free_reserve()
                raise RunWriteError(self.failed)
        try:
            yield
        except Exception as e:  # h5py reports I/O failures as OSError or RuntimeError
            self.failed = f"could not write {what} to {self.path}: {e}"
            self._free_reserve()  # room for closing the file with its status
            raise RunWriteError(self.failed) from None

    # -------------------------------------------------------------- content
    def _create(self) -> None:
        with self._writing("the new run file"):
            self.f = h5py.File(self.part, "w")
            self.f.attrs["format"] = FORMAT
            self.f.attrs["status"] = "running"
            self.f.attrs["created"] = _dt.datetime.now().isoformat(timespec="seconds")
            from .scene import wall_names

            self.f.attrs["wall_names"] = " ".join(wall_names(self.dim))
            self.frames = self.f.create_group("frames")
            self.stages = self.f.create_group("stages")
            self.checks = self.f.create_group("checks")
            self.series = self.f.create_group("series")
            for name, shape in self.fields.items():
                self.series.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape),
                                           dtype=np.int64 if name in ("stage", "step")
                                           else np.float64, chunks=(1024, *shape))

    def write_header(self, meta: dict, scene_toml: str, particles: dict, stage_names) -> None:
        with self._writing("the header"):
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
        with self._writing("the checks"):
            for k, v in values.items():
                if v is not None:
                    self.checks.attrs[k] = v

    def stage(self, name: str, info: dict) -> None:
        with self._writing(f"stage {name!r}"):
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
        with self._writing("the time series", 200 * len(self._rows)):
            n = len(self._rows)
            for name in self.fields:
                ds = self.series[name]
                old = ds.shape[0]
                ds.resize(old + n, axis=0)
                ds[old:] = np.array([r[name] for r in self._rows])
            self._rows.clear()

    def series_length(self) -> int:
        """Rows of /series on disk plus those still buffered."""
        return int(self.series["time"].shape[0]) + len(self._rows)

    def frame(self, attrs: dict, data: dict, contacts: dict | None, wall_contacts: dict | None):
        name = f"{self.nframes:05d}"
        try:
            size = sum(np.asarray(v).nbytes + 1024 for v in data.values()) + sum(
                np.asarray(v).nbytes + 1024 for d in (contacts, wall_contacts) if d is not None
                for v in d.values())
            with self._writing(f"frame {self.nframes}", size):
                g = self.frames.create_group(name)
                for k, v in attrs.items():
                    g.attrs[k] = v
                for k, v in data.items():
                    g.create_dataset(k, data=v)
                for gname, d in (("contacts", contacts), ("wall_contacts", wall_contacts)):
                    if d is not None:
                        sub = g.create_group(gname)
                        for k, v in d.items():
                            sub.create_dataset(k, data=v)
                self.f.flush()
        except RunWriteError:
            with contextlib.suppress(Exception):  # no half-written frame left for readers
                if name in self.frames:
                    del self.frames[name]
            raise
        self.nframes += 1
        self._flush_series()
        with self._writing(f"frame {self.nframes - 1}"):
            self.f.flush()

    # -------------------------------------------------------------- checkpoints
    def checkpoint(self, state: dict, meta: dict) -> None:
        """Store a full state (arrays) and its metadata (JSON-able dict) as the run's newest
        checkpoint. Two slots are written in turn, each marked valid only once complete, so a
        kill during a checkpoint leaves the previous one intact."""
        self._flush_series()
        with self._writing("a checkpoint", sum(np.asarray(v).nbytes + 1024
                                                for v in state.values())):
            root = self.f.require_group("checkpoint")
            seq = int(root.attrs.get("seq", 0)) + 1
            slot = root.require_group(f"slot{seq % 2}")
            slot.attrs["valid"] = False
            self.f.flush()
            for k, v in state.items():
                v = np.asarray(v)
                if k in slot and (slot[k].shape != v.shape or slot[k].dtype != v.dtype):
                    del slot[k]
                if k in slot:
                    slot[k][...] = v
                else:
                    slot.create_dataset(k, data=v)
            meta = dict(meta, nframes=self.nframes, series_length=self.series_length())
            slot.attrs["meta"] = json.dumps(meta, default=_json_default)
            slot.attrs["seq"] = seq
            self.f.flush()
            slot.attrs["valid"] = True
            root.attrs["seq"] = seq
            self.f.flush()

    def truncate(self, nframes: int, series_length: int, stages: list[str]) -> None:
        """Drop what a stopped run wrote after its checkpoint: frames from ``nframes`` on,
        series rows from ``series_length`` on, and the logs of stages not in ``stages``."""
        with self._writing("the truncated run"):
            for name in list(self.frames):
                if int(name) >= nframes:
                    del self.frames[name]
            for name in self.fields:
                self.series[name].resize(series_length, axis=0)
            for name in list(self.stages):
                if name not in stages:
                    del self.stages[name]
            self.nframes = nframes
            self.f.attrs["status"] = "running"
            self.f.flush()

    # -------------------------------------------------------------- closing
    def close(self, status: str) -> str | None:
        """Write the status, close the file and move it onto the run file's path.

        Returns None when done, or a message when the file could not be finished (it then stays
        as ``<path>.part`` and the old run file, if any, is untouched)."""
        if self.f is None:
            return None
        problem = None
        try:
            self._free_reserve()  # room for the last metadata, even on a full disk
            if not self.failed:
                self._flush_series()
            self.f.attrs["status"] = status
            self.f.close()
        except Exception as e:  # noqa: BLE001 - reported to the caller
            problem = f"could not close {self.part}: {e}"
            with contextlib.suppress(Exception):
                self.f.close()
        self.f = None
        if problem is None:
            try:
                with h5py.File(self.part, "r") as chk:  # whole and readable before it replaces
                    chk.attrs["status"]
                fd = os.open(self.part, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
                os.replace(self.part, self.path)
            except Exception as e:  # noqa: BLE001
                problem = f"could not finish {self.path} from {self.part}: {e}"
        self._free_reserve()
        self._release()
        return problem


def read_checkpoint(path: str | Path) -> tuple[dict, dict]:
    """The newest valid checkpoint of a run file: (state arrays, metadata).

    Raises:
        ValueError: the file holds no complete checkpoint.
    """
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != FORMAT:
            raise ValueError(f"{path}: not a tpd run file")
        root = f.get("checkpoint")
        slots = [g for g in (root.values() if root is not None else [])
                 if g.attrs.get("valid", False)]
        if not slots:
            raise ValueError(f"{path}: no checkpoint to resume from (output.checkpoints = "
                             "'none', or the run stopped before its first one)")
        g = max(slots, key=lambda s: int(s.attrs["seq"]))
        state = {k: np.asarray(v) for k, v in g.items()}
        return state, json.loads(g.attrs["meta"])


def resume_source(path: str | Path) -> Path:
    """The file a resume reads: ``<path>.part`` when a killed run left one, else ``path``
    (an interrupted or failed run); ``path`` may also name the ``.part`` itself.

    Raises:
        FileNotFoundError: neither exists.
    """
    p = Path(path)
    if p.name.endswith(".part") and p.is_file():
        return p
    if part_path(p).is_file():
        return part_path(p)
    if p.is_file():
        return p
    raise FileNotFoundError(f"{p}: no run file (nor {part_path(p).name}) to resume")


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
    """What a renderer needs beyond a frame: ``box`` (W, H) m, or (W, D, H) in 3-D (from the
    first frame's walls), and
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
    return {"box": tuple(float(w) for w in walls[1::2]),  # (W, H) or (W, D, H)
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
