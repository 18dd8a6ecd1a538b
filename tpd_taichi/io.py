"""HDF5 run files: one per run, written as the run goes and flushed at every frame, to
``<run>.part`` and moved onto the run file when closed (see :class:`RunWriter`); read back with
:func:`open_run` (a :class:`RunFile`), :func:`read_frame`, :func:`run_context` and :func:`info`.

The layout ("tpd-run 2", SI units, every dataset with a ``units`` attribute) is documented in
docs/run-file.md; in short:

``/`` attributes
    ``format`` ("tpd-run 2"), ``tpd_version``, ``taichi_version``, ``arch``, ``scene_name``,
    ``n_particles``, ``dimension``, ``status`` ("running", "complete", "failed: ..."),
    ``created`` (ISO time), ``wall_names`` (array of strings: left right bottom top).
``/scene``
    the resolved scene (TOML text, defaults filled in).
``/particles``
    ``id`` (N,) int32 0..N-1, ``r`` (N,) m, ``m`` (N,) kg, ``C`` (N,) J/K heat capacity,
    ``material`` (N,) int32 index, and the attribute ``materials`` (array of names).
``/checks``
    attributes: time steps and stability figures (dt_mech, dt_rayleigh, dt_heat, heat limit,
    Eq. 7 ratio, max Biot number, ...), written when known.
``/stages/<name>``
    attributes: kind, t_start, t_end, steps, converged, reason, wall_time.
``/frames/<00000>``
    attributes time (s), heat_time (s), stage, step; datasets ``x`` (N,2) m, ``T`` (N,) K,
    optionally ``v`` (N,2) m/s and ``omega`` (N,) rad/s; ``walls`` (4,) wall positions (x of
    left/right, y of bottom/top, m); groups ``contacts`` (``i, j`` int32, ``fn, fd, ft, xi, a,
    H, q``: pairs i < j, fn the elastic normal force, fd the dashpot, ft the tangential force
    N, xi the spring m, q from j into i W; ``pairs`` (M,2) a virtual dataset over i and j, the
    connectivity that XDMF readers need) and ``wall_contacts`` (``i, wall`` int32, ``fn, fd,
    ft, xi, a, H, q``: q from the wall into the particle).
``/checkpoint/slot0``, ``slot1``
    the two newest full-state checkpoints, written in turn (attributes ``seq``, ``valid``,
    ``meta`` as JSON); see :meth:`RunWriter.checkpoint` and ``Simulation.resume``.
``/series``
    one row per sample: ``time`` s, ``stage`` (index into the attribute ``stages``, an array
    of names), ``step``, ``ke`` J (kinetic energy), ``heat_stored`` J (sum C_i T_i),
    ``piston_y`` m, ``piston_force`` N (force of the bed on the top wall), ``wall_force`` (4,2)
    N (force of each wall on the bed), ``wall_q`` (4,) W and ``wall_energy`` (4,) J (heat from
    each wall into the bed, instantaneous and integrated).

Frame datasets of at least :data:`COMPRESS_MIN_BYTES` are chunked and gzip-compressed (level
1, with the shuffle filter), readable by any HDF5 reader. Files of the first layout ("tpd-run
1": space-joined name lists, no units, int64 wall-contact indices) stay readable everywhere.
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

FORMAT = "tpd-run 2"
READABLE_FORMATS = ("tpd-run 1", "tpd-run 2")   # every layout the readers understand
INDEX_DTYPE = np.int32   # particle, material and wall indices (contacts i, j; wall_contacts i, wall)
COMPRESS_MIN_BYTES = 16384   # frame datasets this large or larger are chunked and compressed
COMPRESSION = dict(compression="gzip", compression_opts=1, shuffle=True)
WALL_NAMES = ("left", "right", "bottom", "top")
# SI unit of every dataset, by group kind and name ("1": a count, an index or a pure number)
UNITS = {
    "particles": dict(id="1", r="m", m="kg", C="J/K", material="1"),
    "frame": dict(x="m", T="K", v="m/s", omega="rad/s", walls="m"),
    "contacts": dict(i="1", j="1", pairs="1", wall="1", fn="N", fd="N", ft="N", xi="m", a="m",
                     H="W/K", q="W"),
    "series": dict(time="s", stage="1", step="1", ke="J", heat_stored="J", piston_y="m",
                   piston_force="N", wall_force="N", wall_q="W", wall_energy="J"),
}
INDEX_FIELDS = ("i", "j", "wall", "material", "id")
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


def _fsync(path: Path) -> None:
    """Write a closed file's data to the disk (before a rename makes it the file to keep)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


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


def _strings(names) -> np.ndarray:
    """A list of names as an HDF5 array of variable-length UTF-8 strings."""
    return np.array([str(n) for n in names], dtype=h5py.string_dtype())


def names_of(value) -> list[str]:
    """A list of names stored as an attribute: an array of strings ("tpd-run 2") or one
    space-joined string ("tpd-run 1")."""
    if value is None:
        return []
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, str):
        return value.split()
    return [v.decode() if isinstance(v, bytes) else str(v) for v in np.asarray(value).ravel()]


def _put(group, name: str, data, units: str | None):
    """Create a dataset with its ``units`` attribute; indices as INDEX_DTYPE; arrays of at
    least COMPRESS_MIN_BYTES chunked and compressed."""
    a = np.asarray(data)
    if name in INDEX_FIELDS:
        a = a.astype(INDEX_DTYPE, copy=False)
    kw = dict(COMPRESSION, chunks=True) if a.size and a.nbytes >= COMPRESS_MIN_BYTES else {}
    ds = group.create_dataset(name, data=a, **kw)
    if units is not None:
        ds.attrs["units"] = units
    return ds


def _pairs(group, m: int) -> None:
    """The (m, 2) connectivity of the contacts in ``group`` as a virtual dataset over its i
    and j (no copy: HDF5 maps the two columns onto them)."""
    lay = h5py.VirtualLayout(shape=(m, 2), dtype=INDEX_DTYPE)
    lay[:, 0] = h5py.VirtualSource(".", group["i"].name, shape=(m,), dtype=INDEX_DTYPE)
    lay[:, 1] = h5py.VirtualSource(".", group["j"].name, shape=(m,), dtype=INDEX_DTYPE)
    group.create_virtual_dataset("pairs", lay).attrs["units"] = "1"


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
        xdmf: write the XDMF sidecar ``<run>.xdmf`` when the file is closed (see
            :func:`tpd_taichi.export.write_xdmf`); None (the default) follows the stored
            scene's ``output.xdmf`` (true unless the scene says otherwise).

    Raises:
        FileExistsError: the file exists and force is False; RunLockedError: another process
        writes it; RunWriteError / OSError: the folder cannot be created or written.
    """

    RESERVE_BYTES = 1 << 20   # kept free beside the run until it is closed
    MARGIN_BYTES = 256 << 10  # free space a write must leave (HDF5 metadata, object headers)

    def __init__(self, path: str | Path, force: bool = False,
                 resume_from: str | Path | None = None, xdmf: bool | None = None,
                 dim: int = 2):
        self.path = Path(path)
        self.xdmf = xdmf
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
                    self._reopen()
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

            self.f.attrs["wall_names"] = _strings(wall_names(self.dim))
            self.frames = self.f.create_group("frames")
            self.stages = self.f.create_group("stages")
            self.checks = self.f.create_group("checks")
            self.series = self.f.create_group("series")
            for name, shape in self.fields.items():
                ds = self.series.create_dataset(
                    name, shape=(0, *shape), maxshape=(None, *shape),
                    dtype=np.int64 if name in ("stage", "step") else np.float64,
                    chunks=(1024, *shape), **COMPRESSION)
                ds.attrs["units"] = UNITS["series"][name]

    def write_header(self, meta: dict, scene_toml: str, particles: dict, stage_names) -> None:
        with self._writing("the header"):
            for k, v in meta.items():
                self.f.attrs[k] = v
            self.f.create_dataset("scene", data=scene_toml)
            g = self.f.create_group("particles")
            n = len(particles["r"])
            _put(g, "id", np.arange(n), "1")
            for k, v in particles.items():
                if k == "materials":
                    g.attrs["materials"] = _strings(v)
                else:
                    _put(g, k, v, UNITS["particles"].get(k))
            self.series.attrs["stages"] = _strings(stage_names)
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
                    _put(g, k, v, UNITS["frame"].get(k))
                for gname, d in (("contacts", contacts), ("wall_contacts", wall_contacts)):
                    if d is not None:
                        sub = g.create_group(gname)
                        for k, v in d.items():
                            _put(sub, k, v, UNITS["contacts"].get(k))
                        if gname == "contacts" and len(d["i"]):
                            _pairs(sub, len(d["i"]))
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
        series rows from ``series_length`` on, and the logs of stages not in ``stages``.

        A run killed in the middle of a write (SIGKILL, power loss) can leave the objects it
        was writing damaged (HDF5 metadata pointing past the end of the file), so that
        deleting them fails; the file is then rebuilt from what the checkpoint covers
        (:meth:`_rebuild`)."""
        try:
            for name in list(self.frames):
                if int(name) >= nframes:
                    del self.frames[name]
            for name in self.fields:
                self.series[name].resize(series_length, axis=0)
            for name in list(self.stages):
                if name not in stages:
                    del self.stages[name]
            self.f.attrs["status"] = "running"
            self.f.flush()
        except Exception:  # noqa: BLE001 - h5py reports a damaged object as OSError/KeyError/...
            with self._writing("the truncated run (rebuilt)", self.part.stat().st_size):
                self._rebuild(nframes, series_length, stages)
        self.nframes = nframes

    def _rebuild(self, nframes: int, series_length: int, stages: list[str]) -> None:
        """Replace the part file by a fresh one holding its attributes, header, checks, the
        frames before ``nframes``, the series rows before ``series_length``, the logs of
        ``stages`` and the newest valid checkpoint: nothing written after that checkpoint
        is read (it may be damaged)."""
        with contextlib.suppress(Exception):
            self.f.close()
        tmp = self.part.with_name(self.part.name + ".rebuild")
        try:
            self._copy_valid(tmp, nframes, series_length, stages)
            _fsync(tmp)  # on the disk before it replaces the part file
            os.replace(tmp, self.part)
        finally:
            with contextlib.suppress(OSError):
                tmp.unlink()
        self._reopen()

    def _reopen(self) -> None:
        """Open the part file for appending, with the handles of its groups."""
        self.f = h5py.File(self.part, "r+")
        self.frames, self.stages = self.f["frames"], self.f["stages"]
        self.checks, self.series = self.f["checks"], self.f["series"]

    def _copy_valid(self, tmp: Path, nframes: int, series_length: int,
                    stages: list[str]) -> None:
        """Write to tmp the part file's content that the checkpoint covers (see _rebuild)."""
        with h5py.File(self.part, "r") as src, h5py.File(tmp, "w") as dst:
            for k, v in src.attrs.items():
                dst.attrs[k] = v
            for name, obj in src.items():
                if name == "frames":
                    g = dst.create_group(name)
                    for fr in obj:
                        if int(fr) < nframes:
                            src.copy(obj[fr], g, name=fr)
                elif name == "stages":
                    g = dst.create_group(name)
                    for st in obj:
                        if st in stages:
                            src.copy(obj[st], g, name=st)
                elif name == "series":
                    g = dst.create_group(name)
                    for k, v in obj.attrs.items():
                        g.attrs[k] = v
                    for fname, ds in obj.items():
                        if ds.shape[0] < series_length:
                            raise ValueError(f"series/{fname} holds {ds.shape[0]} rows, the "
                                             f"checkpoint {series_length}")
                        out = g.create_dataset(fname, data=ds[:series_length],
                                               maxshape=ds.maxshape, chunks=ds.chunks,
                                               **COMPRESSION)
                        for k, v in ds.attrs.items():
                            out.attrs[k] = v
                elif name == "checkpoint":
                    g = dst.create_group(name)
                    valid = [sl for sl in obj.values() if sl.attrs.get("valid", False)]
                    if valid:
                        newest = max(valid, key=lambda sl: int(sl.attrs["seq"]))
                        src.copy(newest, g, name=newest.name.rsplit("/", 1)[-1])
                        g.attrs["seq"] = int(newest.attrs["seq"])
                else:
                    src.copy(obj, dst, name=name)
            dst.attrs["status"] = "running"

    # -------------------------------------------------------------- closing
    def _wants_xdmf(self) -> bool:
        if self.xdmf is not None:
            return bool(self.xdmf)
        try:
            return bool(toml_dict(self.f["scene"][()]).get("output", {}).get("xdmf", True))
        except Exception:  # noqa: BLE001 - no scene (a header that failed): no sidecar
            return False

    def close(self, status: str) -> str | None:
        """Write the status, close the file and move it onto the run file's path; then write
        the XDMF sidecar ``<run>.xdmf`` beside it (unless ``xdmf`` is off). A sidecar that
        cannot be written is a RuntimeWarning, never a lost run file.

        Returns None when done, or a message when the file could not be finished (it then stays
        as ``<path>.part`` and the old run file, if any, is untouched)."""
        if self.f is None:
            return None
        problem = None
        sidecar = False
        try:
            self._free_reserve()  # room for the last metadata, even on a full disk
            if not self.failed:
                self._flush_series()
            self.f.attrs["status"] = status
            sidecar = self._wants_xdmf()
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
                _fsync(self.part)
                os.replace(self.part, self.path)
            except Exception as e:  # noqa: BLE001
                problem = f"could not finish {self.path} from {self.part}: {e}"
        self._free_reserve()
        self._release()
        if problem is None and sidecar:
            self._write_sidecar()
        return problem

    def _write_sidecar(self) -> None:
        import warnings

        try:
            from .export import write_xdmf

            write_xdmf(self.path)
        except Exception as e:  # noqa: BLE001 - the run file is whole; the sidecar can wait
            warnings.warn(f"{self.path}: could not write the XDMF sidecar "
                          f"{self.path.with_suffix('.xdmf')} ({e}); the run file is complete "
                          f"and intact: `tpd export {self.path} --format xdmf` writes one later",
                          RuntimeWarning, stacklevel=3)


def read_checkpoint(path: str | Path) -> tuple[dict, dict]:
    """The newest valid checkpoint of a run file: (state arrays, metadata).

    Raises:
        ValueError: the file holds no complete checkpoint.
    """
    with h5py.File(path, "r") as f:
        check_format(f, path)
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


def check_format(f, path) -> str:
    """The ``format`` attribute of an open run file; ValueError naming the file unless it is
    one of READABLE_FORMATS."""
    fmt = f.attrs.get("format")
    if isinstance(fmt, bytes):
        fmt = fmt.decode(errors="replace")
    if fmt not in READABLE_FORMATS:
        raise ValueError(f"{path}: not a tpd run file (format attribute {fmt!r}, expected "
                         f"{' or '.join(map(repr, READABLE_FORMATS[::-1]))})")
    return fmt


def _plain(v):
    """An attribute value as plain Python (numbers, str, lists of names)."""
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return names_of(v) if v.dtype.kind in "OSU" else v.tolist()
    return v


def _frame_dict(f, name: str) -> dict:
    g = f["frames"][name]
    out = {k: np.asarray(v) for k, v in g.items() if isinstance(v, h5py.Dataset)}
    out.update({k: _plain(g.attrs[k]) for k in g.attrs})
    out["r"] = np.asarray(f["particles/r"])
    for sub in ("contacts", "wall_contacts"):
        if sub in g:  # "pairs" is a view of i and j, for XDMF readers
            out[sub] = {k: np.asarray(v) for k, v in g[sub].items() if k != "pairs"}
    return out


def read_frame(path: str | Path, index: int = -1) -> dict:
    """One frame of a run file as a dict of NumPy arrays (x, T, r, contacts, ...)."""
    with h5py.File(path, "r") as f:
        names = sorted(f["frames"].keys())
        if not names:
            raise ValueError(f"{path}: no frames")
        return _frame_dict(f, names[index])


def frame_count(path: str | Path) -> int:
    """Number of frames in a run file."""
    with h5py.File(path, "r") as f:
        return len(f["frames"])


def toml_dict(text) -> dict:
    """The stored scene (TOML text or bytes) as a dict."""
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover
        import tomli as tomllib
    return tomllib.loads(text.decode() if isinstance(text, bytes) else str(text))


class RunFile:
    """A run file opened for reading (any of READABLE_FORMATS); a context manager that closes
    its HDF5 file. Open it with :func:`open_run`.

    Attributes and methods: ``path``, ``format``, ``status``, ``attrs`` (root attributes),
    ``scene`` (the stored scene as a dict), ``checks`` (dict), ``stages`` (dict of stage logs
    in run order), ``wall_names``, ``materials``, ``particles()`` (id, r m, m kg, C J/K,
    material), ``len(run)`` frames, ``run.frame(k)`` (a dict as :func:`read_frame`: x m, T K,
    r m, walls m, optional v m/s and omega rad/s, attributes time s, heat_time s, stage, step,
    and the contacts and wall_contacts dicts), ``run.frame_at(time=...)``, ``times`` (frame
    times, s), iteration over the frames, ``series()`` (dict of arrays) and
    ``series_dataset()`` (an xarray.Dataset).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: run file not found")
        self._f = h5py.File(self.path, "r")
        try:
            self.format = check_format(self._f, self.path)
            self._names = sorted(self._f["frames"].keys())
        except BaseException:
            self._f.close()
            raise
        self._times = None
        self._scene = None

    # ------------------------------------------------------------ file
    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "RunFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<RunFile {self.path} ({self.format}, {self.status}, {len(self)} frames)>"

    @property
    def h5(self) -> h5py.File:
        """The open h5py file (read only)."""
        return self._f

    # ------------------------------------------------------------ metadata
    @property
    def attrs(self) -> dict:
        """The root attributes as plain Python values (name lists as lists)."""
        return {k: _plain(v) for k, v in self._f.attrs.items()}

    @property
    def status(self) -> str:
        return str(_plain(self._f.attrs.get("status", "")))

    @property
    def scene_text(self) -> str:
        t = self._f["scene"][()]
        return t.decode() if isinstance(t, bytes) else str(t)

    @property
    def scene(self) -> dict:
        """The resolved scene the run was made from (TOML parsed to a dict)."""
        if self._scene is None:
            self._scene = toml_dict(self.scene_text)
        return self._scene

    @property
    def checks(self) -> dict:
        return {k: _plain(v) for k, v in self._f["checks"].attrs.items()}

    @property
    def stages(self) -> dict:
        """Stage logs (kind, t_start, t_end s, steps, converged, reason, wall_time s), in the
        order they ran."""
        items = sorted(self._f["stages"].items(), key=lambda kv: kv[1].attrs.get("t_start", 0))
        return {name: {k: _plain(v) for k, v in g.attrs.items()} for name, g in items}

    @property
    def wall_names(self) -> list[str]:
        return names_of(self._f.attrs.get("wall_names")) or list(WALL_NAMES)

    @property
    def materials(self) -> list[str]:
        return names_of(self._f["particles"].attrs.get("materials"))

    @property
    def series_stages(self) -> list[str]:
        """The stage names that /series/stage indexes."""
        return names_of(self._f["series"].attrs.get("stages"))

    def particles(self) -> dict:
        """id, r (m), m (kg), C (J/K), material (index into ``materials``)."""
        g = self._f["particles"]
        out = {k: np.asarray(v) for k, v in g.items()}
        out.setdefault("id", np.arange(len(out["r"]), dtype=INDEX_DTYPE))
        return out

    # ------------------------------------------------------------ frames
    def __len__(self) -> int:
        return len(self._names)

    @property
    def frame_names(self) -> list[str]:
        """The frame groups under /frames, in order."""
        return list(self._names)

    def frame(self, k: int) -> dict:
        """Frame k (negative counts from the end); IndexError outside the run's frames."""
        n = len(self._names)
        if not -n <= k < n:
            raise IndexError(f"{self.path}: frame {k} out of range (the run has {n} frames)")
        return _frame_dict(self._f, self._names[k])

    def __getitem__(self, k: int) -> dict:
        return self.frame(k)

    def __iter__(self):
        for k in range(len(self._names)):
            yield self.frame(k)

    @property
    def times(self) -> np.ndarray:
        """The time (s) of every frame."""
        if self._times is None:
            self._times = np.array([float(self._f["frames"][n].attrs["time"])
                                    for n in self._names])
        return self._times

    def frame_index_at(self, time: float) -> int:
        """The index of the frame nearest to ``time`` (s; the earlier one on a tie)."""
        if not self._names:
            raise ValueError(f"{self.path}: the run file has no frames")
        return int(np.argmin(np.abs(self.times - float(time))))

    def frame_at(self, time: float) -> dict:
        """The frame nearest to ``time`` (s)."""
        return self.frame(self.frame_index_at(time))

    # ------------------------------------------------------------ series
    def series(self) -> dict:
        """The time series as NumPy arrays, one row per sample (see SERIES_FIELDS; time s,
        ke J, heat_stored J, piston_y m, piston_force N, wall_force (n,4,2) N, wall_q (n,4)
        W, wall_energy (n,4) J, stage an index into ``series_stages``, step)."""
        return {k: np.asarray(v) for k, v in self._f["series"].items()}

    def series_dataset(self):
        """The time series as an ``xarray.Dataset`` over the dimension ``time`` (s), with
        the coordinates ``stage`` (names), ``step``, ``wall`` (names) and ``axis`` (x, y),
        and the unit of each variable in its ``units`` attribute.

        Raises:
            ImportError: xarray is not installed (``pip install 'tpd-taichi[analysis]'``).
        """
        try:
            import xarray as xr
        except ImportError:
            raise ImportError("RunFile.series_dataset needs xarray, an optional dependency: "
                              "pip install 'tpd-taichi[analysis]' (or pip install xarray); "
                              "RunFile.series() gives the same data as NumPy arrays") from None
        s = self.series()
        names = self.series_stages
        stage = [names[i] if 0 <= i < len(names) else str(i) for i in s["stage"].tolist()]
        dims = {(): ("time",), (4,): ("time", "wall"), (4, 2): ("time", "wall", "axis")}
        data = {}
        for k, v in s.items():
            if k in ("time", "stage", "step"):
                continue
            data[k] = xr.Variable(dims[v.shape[1:]], v,
                                  attrs={"units": UNITS["series"].get(k, "")})
        coords = {"time": ("time", s["time"], {"units": "s"}),
                  "stage": ("time", np.array(stage, dtype=object)),
                  "step": ("time", s["step"], {"units": "1"}),
                  "wall": ("wall", self.wall_names), "axis": ("axis", ["x", "y"])}
        return xr.Dataset(data, coords=coords,
                          attrs={"run_file": str(self.path), "format": self.format,
                                 "scene_name": str(self.attrs.get("scene_name", ""))})


def open_run(path: str | Path) -> RunFile:
    """Open a run file for reading (a :class:`RunFile`; use it in a ``with`` block).

    Raises:
        FileNotFoundError: no such file; OSError: not HDF5, truncated or damaged;
        ValueError: HDF5 but not a tpd run file; KeyError: a required group is missing.
    """
    return RunFile(path)


def run_context(path: str | Path) -> dict:
    """What a renderer needs beyond a frame: ``box`` (W, H) m, or (W, D, H) in 3-D (from the
    first frame's walls), and
    ``T_range``, the scene's temperature range (coldest and hottest of the initial and the
    fixed-wall temperatures, K)."""
    with open_run(path) as run:
        if not len(run):
            raise ValueError(f"{path}: the run file has no frames")
        g = run.h5["frames"][run.frame_names[0]]
        T0 = np.asarray(g["T"])
        walls = np.asarray(g["walls"])
        d = run.scene
    temps = [w["temperature"] for w in d.get("walls", {}).values()
             if w.get("thermal") == "fixed" and "temperature" in w]
    if len(T0):
        temps += [float(T0.min()), float(T0.max())]
    return {"box": tuple(float(w) for w in walls[1::2]),  # (W, H) or (W, D, H)
            "T_range": (min(temps), max(temps)) if temps else None, "scene": d}


def info(path: str | Path) -> str:
    """A human summary of a run file."""
    with open_run(path) as run:
        a = run.attrs
        lines = [f"{path}", f"  scene      {a.get('scene_name')}  ({a.get('n_particles')} "
                 f"particles, dimension {a.get('dimension')})",
                 f"  status     {a.get('status')}",
                 f"  format     {run.format}",
                 f"  versions   tpd {a.get('tpd_version')}, taichi {a.get('taichi_version')}, "
                 f"arch {a.get('arch')}",
                 f"  frames     {len(run)}",
                 f"  series     {run.h5['series/time'].shape[0]} samples"]
        for name, s in run.stages.items():
            lines.append(f"  stage {name:<10s} {s.get('kind')}: t = {s.get('t_start', 0):.6g} .. "
                         f"{s.get('t_end', float('nan')):.6g} s, {s.get('steps')} steps, "
                         f"{s.get('reason', '')}")
        checks = run.checks
        if checks:
            lines.append("  checks")
            for k, v in checks.items():
                lines.append(f"    {k:<22s} {v:.6g}" if isinstance(v, float)
                             else f"    {k:<22s} {v}")
        return "\n".join(lines)
