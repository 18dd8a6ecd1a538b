"""Export a run file to formats other tools open: ``tpd export RUN.h5 --format FORMAT``.

* ``xdmf``: an XDMF 3 file (:func:`write_xdmf`) that points into the run file's own HDF5
  datasets (no copy): ParaView and VisIt open the particles as points and the contact network
  as lines, one time step per frame. The same file is written beside every run file when it is
  closed (``run.xdmf``, scene key ``output.xdmf``).
* ``vtk``: one VTK XML unstructured grid per frame and kind (``run_00000.vtu`` the particles as
  vertex cells with point data, ``run_contacts_00000.vtu`` the contacts as line cells with cell
  data), written by meshio, and a ParaView collection (``run.pvd``, ``run_contacts.pvd``) that
  lists them with their times.
* ``lammps-dump``: one LAMMPS text dump (``run.lammpstrj``, the layout of LAMMPS's ``dump
  custom`` with ``dump_modify units yes time yes``, which OVITO reads) with radius, temperature,
  velocity and spin per particle.
* ``csv``: per frame ``run_particles_00000.csv``, ``run_contacts_00000.csv`` and
  ``run_wall_contacts_00000.csv``, each with one header row naming the column and its unit,
  and ``run_frames.csv`` listing the frames (time, stage, step, files).

All values are SI (m, K, N, W/K, W, m/s, rad/s, kg). Every output file is written under a
temporary name and renamed when all are complete, after every check: a bad input (missing,
damaged or foreign file, unknown format, empty frame selection, existing outputs without
``force``) raises :class:`ExportError` before anything is written.
"""

from __future__ import annotations

import contextlib
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from . import io

FORMATS = ("xdmf", "vtk", "lammps-dump", "csv")
CONTACT_FIELDS = ("fn", "fd", "ft", "xi", "a", "H", "q")   # per-contact values, all f64


class ExportError(ValueError):
    """An export that cannot be made (bad run file, format, frame selection, or outputs that
    exist); the message names the file and what was expected. Nothing was written."""


# --------------------------------------------------------------------------- XDMF
def _number_type(dtype) -> tuple[str, str]:
    dtype = np.dtype(dtype)
    kind = {"i": "Int", "u": "UInt", "f": "Float"}[dtype.kind]
    return kind, str(dtype.itemsize)


def _hdf_item(parent, href: str, ds) -> ET.Element:
    """A DataItem that names the HDF5 dataset ``ds`` of the run file (no copy)."""
    kind, prec = _number_type(ds.dtype)
    e = ET.SubElement(parent, "DataItem", Dimensions=" ".join(map(str, ds.shape)),
                      NumberType=kind, Precision=prec, Format="HDF")
    e.text = f"{href}:{ds.name}"
    return e


def _xml_item(parent, values: np.ndarray) -> ET.Element:
    """A DataItem holding its values inline (only for what a tpd-run 1 file does not store
    in a shape XDMF can point at: the particle ids and the contact pairs)."""
    kind, prec = _number_type(values.dtype)
    e = ET.SubElement(parent, "DataItem", Dimensions=" ".join(map(str, values.shape)),
                      NumberType=kind, Precision=prec, Format="XML")
    e.text = " ".join(map(str, values.ravel().tolist()))
    return e


def _attribute(grid, name: str, href: str, ds, center: str) -> None:
    kind = "Vector" if len(ds.shape) == 2 else "Scalar"
    a = ET.SubElement(grid, "Attribute", Name=name, AttributeType=kind, Center=center)
    _hdf_item(a, href, ds)


def xdmf_tree(run: "io.RunFile", href: str, frames: list[int] | None = None) -> ET.ElementTree:
    """The XDMF document of a run's frames (default all): a Domain holding two temporal
    collections, ``contacts`` (Polyline cells between the centres of each touching pair,
    cell attributes fn, fd, ft, xi, a, H, q) and ``particles`` (Polyvertex cells, point
    attributes radius, material, T and, when stored, v and omega), one Uniform grid per frame
    with its Time. Geometry is ``XY``: the frames' (N, 2) positions as stored (ParaView,
    VisIt and meshio set z = 0). ``href`` is the run file's path as the XDMF file will see
    it (relative to the XDMF file's folder)."""
    f = run.h5
    idx = list(range(len(run))) if frames is None else list(frames)
    pg = f["particles"]
    n = pg["r"].shape[0]
    root = ET.Element("Xdmf", Version="3.0")
    dom = ET.SubElement(root, "Domain")
    coll = {k: ET.SubElement(dom, "Grid", Name=k, GridType="Collection",
                             CollectionType="Temporal") for k in ("contacts", "particles")}
    ids_inline = np.arange(n, dtype=io.INDEX_DTYPE)
    for k in idx:
        name = run.frame_names[k]
        g = f["frames"][name]
        t = repr(float(g.attrs["time"]))
        # particles
        grid = ET.SubElement(coll["particles"], "Grid", Name=f"particles_{name}",
                             GridType="Uniform")
        ET.SubElement(grid, "Time", Value=t)
        top = ET.SubElement(grid, "Topology", TopologyType="Polyvertex",
                            NumberOfElements=str(n), NodesPerElement="1")
        if "id" in pg:
            _hdf_item(top, href, pg["id"])
        else:
            _xml_item(top, ids_inline)
        geo = ET.SubElement(grid, "Geometry",
                            GeometryType="XY" if g["x"].shape[1] == 2 else "XYZ")
        _hdf_item(geo, href, g["x"])
        _attribute(grid, "radius", href, pg["r"], "Node")
        if "material" in pg:
            _attribute(grid, "material", href, pg["material"], "Node")
        for key in ("T", "v", "omega"):
            if key in g:
                _attribute(grid, key, href, g[key], "Node")
        # contacts
        if "contacts" not in g:
            continue
        c = g["contacts"]
        m = c["i"].shape[0]
        grid = ET.SubElement(coll["contacts"], "Grid", Name=f"contacts_{name}",
                             GridType="Uniform")
        ET.SubElement(grid, "Time", Value=t)
        top = ET.SubElement(grid, "Topology", TopologyType="Polyline",
                            NumberOfElements=str(m), NodesPerElement="2")
        if m and "pairs" in c:
            _hdf_item(top, href, c["pairs"])
        elif m:
            _xml_item(top, np.stack([c["i"][()], c["j"][()]], axis=1).astype(io.INDEX_DTYPE))
        geo = ET.SubElement(grid, "Geometry",
                            GeometryType="XY" if g["x"].shape[1] == 2 else "XYZ")
        _hdf_item(geo, href, g["x"])
        if m:
            for key in CONTACT_FIELDS:
                if key in c:
                    _attribute(grid, key, href, c[key], "Cell")
    if not len(coll["contacts"]):
        dom.remove(coll["contacts"])
    ET.indent(root, space=" ")
    return ET.ElementTree(root)


def _href(run_path: Path, target: Path) -> str:
    return Path(os.path.relpath(run_path.resolve(), target.resolve().parent)).as_posix()


def _write_tree(tree: ET.ElementTree, tmp: Path) -> None:
    with open(tmp, "wb") as fh:
        fh.write(b'<?xml version="1.0" encoding="utf-8"?>\n')
        tree.write(fh, encoding="utf-8", xml_declaration=False)
        fh.write(b"\n")


def write_xdmf(run_path: str | Path, target: str | Path | None = None,
               frames: list[int] | None = None) -> Path:
    """Write the XDMF file of a run file (default ``<run>.xdmf`` beside it; see
    :func:`xdmf_tree`), atomically (a temporary name, then a rename). Returns its path."""
    run_path = Path(run_path)
    target = Path(target) if target is not None else run_path.with_suffix(".xdmf")
    with io.open_run(run_path) as run:
        tree = xdmf_tree(run, _href(run_path, target), frames)
    tmp = target.with_name(f".{target.name}.tmp")
    try:
        _write_tree(tree, tmp)
        os.replace(tmp, target)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    return target


# --------------------------------------------------------------------------- helpers
def _pad3(a: np.ndarray) -> np.ndarray:
    """(n, 2) vectors as (n, 3) with z = 0 (VTK and LAMMPS are 3-D)."""
    out = np.zeros((a.shape[0], 3), dtype=np.float64)
    out[:, :a.shape[1]] = a
    return out


def _open(path: Path):
    """The run file, or ExportError naming it and what was expected."""
    if not path.is_file():
        raise ExportError(f"{path}: run file not found")
    try:
        run = io.open_run(path)
    except ValueError as e:
        raise ExportError(str(e)) from None
    except KeyError as e:
        raise ExportError(f"{path}: incomplete run file: a group or dataset is missing "
                          f"({e.args[0] if e.args else e}); expected a complete tpd run "
                          "file (docs/run-file.md)") from None
    except OSError as e:
        raise ExportError(f"{path}: not a readable HDF5 run file (not HDF5, truncated or "
                          f"damaged: {e}); expected a run.h5 written by tpd run") from None
    return run


def _frame(run, k: int) -> dict:
    try:
        return run.frame(k)
    except (KeyError, OSError) as e:
        raise ExportError(f"{run.path}: frame {k} cannot be read ({e}); expected a complete "
                          "tpd run file (docs/run-file.md)") from None


def _targets(fmt: str, stem: str, out: Path, idx: list[int], has_contacts: bool) -> list[Path]:
    if fmt == "xdmf":
        return [out / f"{stem}.xdmf"]
    if fmt == "lammps-dump":
        return [out / f"{stem}.lammpstrj"]
    if fmt == "vtk":
        files = [out / f"{stem}_{k:05d}.vtu" for k in idx] + [out / f"{stem}.pvd"]
        if has_contacts:
            files += [out / f"{stem}_contacts_{k:05d}.vtu" for k in idx]
            files += [out / f"{stem}_contacts.pvd"]
        return files
    files = [out / f"{stem}_frames.csv"] + [out / f"{stem}_particles_{k:05d}.csv" for k in idx]
    if has_contacts:
        files += [out / f"{stem}_{kind}_{k:05d}.csv" for kind in ("contacts", "wall_contacts")
                  for k in idx]
    return files


# --------------------------------------------------------------------------- VTK
def _pvd(entries: list[tuple[float, str]]) -> ET.ElementTree:
    """A ParaView data collection (.pvd) of (time, file) pairs."""
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    col = ET.SubElement(root, "Collection")
    for t, name in entries:
        ET.SubElement(col, "DataSet", timestep=repr(float(t)), group="", part="0", file=name)
    ET.indent(root, space=" ")
    return ET.ElementTree(root)


def _write_vtk(run, idx, tmp_of, stem: str, has_contacts: bool) -> None:
    import meshio

    p = run.particles()
    n = len(p["r"])
    verts = np.arange(n, dtype=np.int64).reshape(-1, 1)
    pv, cv = [], []
    for k in idx:
        fr = _frame(run, k)
        pts = _pad3(fr["x"])
        pdata = {"radius": p["r"], "material": p["material"].astype(np.int32), "T": fr["T"]}
        if "v" in fr:
            pdata["v"] = _pad3(fr["v"])
        if "omega" in fr:
            pdata["omega"] = fr["omega"]
        name = f"{stem}_{k:05d}.vtu"
        meshio.write(tmp_of(name), meshio.Mesh(pts, [("vertex", verts)], point_data=pdata),
                     file_format="vtu")
        pv.append((fr["time"], name))
        if not has_contacts:
            continue
        c = fr.get("contacts") or {"i": np.zeros(0, int), "j": np.zeros(0, int)}
        lines = np.stack([c["i"], c["j"]], axis=1).astype(np.int64)
        cname = f"{stem}_contacts_{k:05d}.vtu"
        if len(lines):
            mesh = meshio.Mesh(pts, [("line", lines)],
                               cell_data={f: [c[f]] for f in CONTACT_FIELDS if f in c})
        else:  # no contact in this frame: the points alone
            mesh = meshio.Mesh(pts, [])
        meshio.write(tmp_of(cname), mesh, file_format="vtu")
        cv.append((fr["time"], cname))
    _write_tree(_pvd(pv), tmp_of(f"{stem}.pvd"))
    if has_contacts:
        _write_tree(_pvd(cv), tmp_of(f"{stem}_contacts.pvd"))


# --------------------------------------------------------------------------- LAMMPS
def _write_lammps(run, idx, tmp_of, stem: str) -> None:
    p = run.particles()
    n = len(p["r"])
    ids = np.arange(1, n + 1)
    types = p["material"].astype(np.int64) + 1
    zhalf = float(p["r"].max()) if n else 1.0
    with open(tmp_of(f"{stem}.lammpstrj"), "w") as fh:
        fh.write("ITEM: UNITS\nsi\n")
        for k in idx:
            fr = _frame(run, k)
            w = [float(v) for v in fr["walls"]]
            cols = ["id", "type", "x", "y", "z", "radius", "mass", "T"]
            data = [ids, types, fr["x"][:, 0], fr["x"][:, 1], np.zeros(n), p["r"], p["m"],
                    fr["T"]]
            if "v" in fr:
                cols += ["vx", "vy", "vz"]
                data += [fr["v"][:, 0], fr["v"][:, 1], np.zeros(n)]
            if "omega" in fr:
                cols += ["omegaz"]
                data += [fr["omega"]]
            fh.write(f"ITEM: TIME\n{float(fr['time'])!r}\n")
            fh.write(f"ITEM: TIMESTEP\n{int(fr['step'])}\n")
            fh.write(f"ITEM: NUMBER OF ATOMS\n{n}\n")
            fh.write("ITEM: BOX BOUNDS ff ff pp\n")
            fh.write(f"{w[0]!r} {w[1]!r}\n{w[2]!r} {w[3]!r}\n{-zhalf!r} {zhalf!r}\n")
            fh.write(f"ITEM: ATOMS {' '.join(cols)}\n")
            np.savetxt(fh, np.column_stack(data), fmt=["%d", "%d"] + ["%.17g"] * (len(cols) - 2))


# --------------------------------------------------------------------------- CSV
PARTICLE_COLUMNS = (("id", "1"), ("material", "1"), ("x", "m"), ("y", "m"), ("r", "m"),
                    ("m", "kg"), ("T", "K"))


def _csv(path: Path, header: list[str], columns: list[np.ndarray], ints: int) -> None:
    n = len(columns[0]) if columns else 0
    data = np.column_stack(columns) if n else np.zeros((0, len(header)))
    np.savetxt(path, data, delimiter=",", header=",".join(header), comments="",
               fmt=["%d"] * ints + ["%.17g"] * (len(header) - ints))


def _write_csv(run, idx, tmp_of, stem: str, has_contacts: bool) -> None:
    import csv

    p = run.particles()
    units = io.UNITS["contacts"]
    rows = []
    for k in idx:
        fr = _frame(run, k)
        header = [f"{c} [{u}]" for c, u in PARTICLE_COLUMNS]
        cols = [p["id"], p["material"], fr["x"][:, 0], fr["x"][:, 1], p["r"], p["m"], fr["T"]]
        if "v" in fr:
            header += ["vx [m/s]", "vy [m/s]"]
            cols += [fr["v"][:, 0], fr["v"][:, 1]]
        if "omega" in fr:
            header += ["omega [rad/s]"]
            cols += [fr["omega"]]
        files = [f"{stem}_particles_{k:05d}.csv"]
        _csv(tmp_of(files[0]), header, cols, 2)
        if has_contacts:
            for kind, first in (("contacts", ("i", "j")), ("wall_contacts", ("i", "wall"))):
                c = fr.get(kind) or {}
                names = list(first) + [f for f in CONTACT_FIELDS]
                cols = [np.asarray(c.get(f, np.zeros(0))) for f in names]
                files.append(f"{stem}_{kind}_{k:05d}.csv")
                _csv(tmp_of(files[-1]), [f"{f} [{units[f]}]" for f in names], cols, 2)
        rows.append([k, repr(float(fr["time"])), repr(float(fr.get("heat_time", 0.0))),
                     fr.get("stage", ""), int(fr.get("step", 0)), " ".join(files)])
    with open(tmp_of(f"{stem}_frames.csv"), "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame [1]", "time [s]", "heat_time [s]", "stage", "step [1]", "files"])
        w.writerows(rows)


# --------------------------------------------------------------------------- entry point
def export_run(path: str | Path, fmt: str, frames: str = ":", out_dir: str | Path | None = None,
               force: bool = False) -> dict:
    """Export the frames ``frames`` (a Python slice ``START:STOP:STEP`` over the saved frames,
    or one index) of the run file ``path`` in the format ``fmt`` (one of FORMATS) into
    ``out_dir`` (default: ``export/`` beside the run file).

    Returns: dict with ``files`` (the paths written), ``frames`` (the frame indices) and
    ``out_dir``.

    Raises:
        ExportError: a missing, damaged or foreign run file, an unknown format, a frame
            selection that is malformed or selects nothing, or outputs that exist (without
            force); nothing is written then. OSError: the output folder cannot be written.
    """
    from .render import RenderError, parse_frames

    path = Path(path)
    if fmt not in FORMATS:
        raise ExportError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    run = _open(path)
    with run:
        if not len(run):
            raise ExportError(f"{path}: the run file has no frames to export")
        try:
            idx = parse_frames(frames, len(run))
        except RenderError as e:
            raise ExportError(f"{path}: {e}") from None
        out = Path(out_dir) if out_dir is not None else path.parent / "export"
        stem = path.stem
        has_contacts = any("contacts" in run.h5["frames"][run.frame_names[k]] for k in idx)
        targets = _targets(fmt, stem, out, idx, has_contacts)
        existing = [t for t in targets if t.exists()]
        if existing and not force:
            raise ExportError(f"{len(existing)} output file(s) exist (first: {existing[0]}); "
                              "pass --force to overwrite them (or -o DIR)")
        made = not out.exists()
        out.mkdir(parents=True, exist_ok=True)
        tmps: dict[str, Path] = {}
        done = False

        def tmp_of(name: str) -> Path:
            tmps[name] = out / f".{name}.tmp"
            return tmps[name]

        try:
            if fmt == "xdmf":
                _write_tree(xdmf_tree(run, _href(path, targets[0]), idx), tmp_of(targets[0].name))
            elif fmt == "vtk":
                _write_vtk(run, idx, tmp_of, stem, has_contacts)
            elif fmt == "lammps-dump":
                _write_lammps(run, idx, tmp_of, stem)
            else:
                _write_csv(run, idx, tmp_of, stem, has_contacts)
            for name, tmp in tmps.items():
                os.replace(tmp, out / name)
            done = True
        finally:
            for tmp in tmps.values():
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
            if made and not done:
                with contextlib.suppress(OSError):
                    out.rmdir()  # only if it is still empty
    return dict(files=[out / name for name in tmps], frames=idx, out_dir=out)
