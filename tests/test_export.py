"""``tpd export`` and the run.xdmf sidecar, each export read back by a library that did not
write it: VTK's own XDMF reader (the one ParaView ships as "XDMF Reader") and xml.etree for the
XDMF, meshio's XDMF time-series reader, VTK's XML reader for the .vtu files (meshio wrote
them), numpy for the LAMMPS dump and the CSV tables; bad input: exit 2, nothing written."""

import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np
import pytest

import tpd_taichi
from tpd_taichi import io
from tpd_taichi.cli import main

from conftest import ROOT, make_scene

V1 = ROOT / "tests" / "data" / "run_v1.h5"
SCENE = make_scene({
    "time.dt_mech": 3e-7,
    "stages": [{"kind": "pack", "max_time": 6000 * 3e-7 * (1 - 1e-9), "frames": 2,
                "series_every": 2000, "ke_threshold": 1e-30, "damping": 200.0},
               {"kind": "heat", "mechanics": "coupled", "duration": 40 * 3e-7, "frames": 2,
                "series_every": 10}],
    "output.velocities": True,
})


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A run made with the API (large frame datasets compressed: COMPRESS_MIN_BYTES = 0) and
    its frames as the reader returns them."""
    out = tmp_path_factory.mktemp("export") / "run.h5"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(io, "COMPRESS_MIN_BYTES", 0)
        tpd_taichi.Simulation(tpd_taichi.Scene.from_dict(SCENE), arch="cpu", output=out).run()
    with tpd_taichi.open_run(out) as r:
        frames = list(r)
        p = r.particles()
    assert len(frames[-1]["contacts"]["i"]) > 0       # a contact network to export
    return dict(path=out, frames=frames, particles=p)


# ------------------------------------------------------------------------------ XDMF
def _hdf_items(xdmf: Path):
    """(DataItem element, h5 file path, dataset path) for every HDF DataItem."""
    root = ET.parse(xdmf).getroot()
    out = []
    for e in root.iter("DataItem"):
        if e.get("Format") == "HDF":
            file, dset = e.text.strip().split(":")
            out.append((e, (xdmf.parent / file).resolve(), dset))
    return root, out


def _check_items_resolve(xdmf: Path, h5: Path) -> int:
    root, items = _hdf_items(xdmf)
    assert root.tag == "Xdmf" and root.get("Version") == "3.0"
    with h5py.File(h5, "r") as f:
        for e, file, dset in items:
            assert file == h5.resolve(), e.text
            ds = f[dset]
            assert tuple(int(d) for d in e.get("Dimensions").split()) == ds.shape, dset
            kind = {"i": "Int", "u": "UInt", "f": "Float"}[ds.dtype.kind]
            assert (e.get("NumberType"), int(e.get("Precision"))) == (kind, ds.dtype.itemsize)
    return len(items)


def test_sidecar_written_beside_the_run_and_every_path_resolves(run):
    xdmf = run["path"].with_suffix(".xdmf")
    assert xdmf.is_file()
    assert _check_items_resolve(xdmf, run["path"]) > 10
    root = ET.parse(xdmf).getroot()
    coll = {g.get("Name"): g for g in root.find("Domain").findall("Grid")}
    assert set(coll) == {"particles", "contacts"}
    for name, g in coll.items():
        assert g.get("GridType") == "Collection" and g.get("CollectionType") == "Temporal"
        steps = g.findall("Grid")
        assert [float(s.find("Time").get("Value")) for s in steps] == \
            [fr["time"] for fr in run["frames"]]
    top = coll["particles"].find("Grid").find("Topology")
    assert top.get("TopologyType") == "Polyvertex"
    assert coll["contacts"].find("Grid").find("Topology").get("TopologyType") == "Polyline"
    assert not list(xdmf.parent.glob(".*.tmp"))


def _vtk_blocks(xdmf: Path):
    """{time: {block name: vtkUnstructuredGrid}} read by VTK's XDMF reader."""
    vtk_xdmf = pytest.importorskip("vtkmodules.vtkIOXdmf2")
    from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline as S

    r = vtk_xdmf.vtkXdmfReader()
    r.SetFileName(str(xdmf))
    r.UpdateInformation()
    out = {}
    for t in r.GetOutputInformation(0).Get(S.TIME_STEPS()):
        r.UpdateTimeStep(t)
        mb = r.GetOutputDataObject(0)
        out[t] = {mb.GetMetaData(b).Get(mb.NAME()): _copy(mb.GetBlock(b))
                  for b in range(mb.GetNumberOfBlocks())}
    return out


def _copy(ds):
    c = ds.NewInstance()
    c.DeepCopy(ds)
    return c


def _check_vtk_grid(blocks, frames, particles):
    from vtkmodules.util.numpy_support import vtk_to_numpy

    assert sorted(blocks) == [fr["time"] for fr in frames]
    n = len(particles["r"])
    for fr in frames:
        b = blocks[fr["time"]]
        pg = b["particles"]
        assert pg.GetNumberOfPoints() == n and pg.GetNumberOfCells() == n
        pts = vtk_to_numpy(pg.GetPoints().GetData())
        np.testing.assert_array_equal(pts[:, :2], fr["x"])
        np.testing.assert_array_equal(pts[:, 2], 0.0)
        pd = pg.GetPointData()
        np.testing.assert_array_equal(vtk_to_numpy(pd.GetArray("T")), fr["T"])
        np.testing.assert_array_equal(vtk_to_numpy(pd.GetArray("radius")), particles["r"])
        np.testing.assert_array_equal(vtk_to_numpy(pd.GetArray("omega")), fr["omega"])
        np.testing.assert_array_equal(vtk_to_numpy(pd.GetArray("v"))[:, :2], fr["v"])
        c = fr["contacts"]
        cg = b["contacts"]
        assert cg.GetNumberOfCells() == len(c["i"])
        ids = [tuple(cg.GetCell(k).GetPointId(q) for q in range(2)) for k in range(len(c["i"]))]
        assert ids == list(zip(c["i"].tolist(), c["j"].tolist()))
        if len(c["i"]):
            for name in ("fn", "ft", "H", "q"):
                np.testing.assert_array_equal(vtk_to_numpy(cg.GetCellData().GetArray(name)),
                                              c[name])


def test_sidecar_read_by_vtk_xdmf_reader(run):
    """VTK's XDMF reader sees the particles as points with T, radius, v, omega, and the
    contacts as lines between the right centres with fn, ft, H, q, at every frame time."""
    _check_vtk_grid(_vtk_blocks(run["path"].with_suffix(".xdmf")), run["frames"],
                    run["particles"])


def test_sidecar_read_by_meshio_time_series_reader(run):
    meshio = pytest.importorskip("meshio")
    with meshio.xdmf.TimeSeriesReader(run["path"].with_suffix(".xdmf")) as r:
        points, cells = r.read_points_cells()
        np.testing.assert_array_equal(points, run["frames"][0]["x"])
        assert cells[0].type == "vertex" and len(cells[0].data) == len(run["particles"]["r"])
        assert r.num_steps == len(run["frames"])
        for k, fr in enumerate(run["frames"]):
            t, pdata, _ = r.read_data(k)
            assert t == fr["time"]
            np.testing.assert_array_equal(pdata["T"], fr["T"])


def test_export_xdmf_selected_frames_into_another_folder(run, tmp_path, capsys):
    out = tmp_path / "x"
    assert main(["export", str(run["path"]), "--format", "xdmf", "--frames", "1::2",
                 "-o", str(out)]) == 0
    xdmf = out / "run.xdmf"
    assert "run.xdmf" in capsys.readouterr().out
    _check_items_resolve(xdmf, run["path"])          # a relative path back to the run file
    sel = run["frames"][1::2]
    _check_vtk_grid(_vtk_blocks(xdmf), sel, run["particles"])


def test_export_xdmf_of_a_first_layout_file(tmp_path):
    """A tpd-run 1 file has no particle ids and no pairs view: those two go inline, the rest
    is read from the file."""
    run = tmp_path / "old.h5"
    run.write_bytes(V1.read_bytes())
    assert main(["export", str(run), "--format", "xdmf", "-o", str(tmp_path)]) == 0
    _check_items_resolve(tmp_path / "old.xdmf", run)
    with tpd_taichi.open_run(run) as r:
        frames, p = list(r), r.particles()
    _check_vtk_grid(_vtk_blocks(tmp_path / "old.xdmf"), frames, p)


# ------------------------------------------------------------------------------ VTK
def _vtu(path: Path):
    xml = pytest.importorskip("vtkmodules.vtkIOXML")
    r = xml.vtkXMLUnstructuredGridReader()
    r.SetFileName(str(path))
    r.Update()
    return r.GetOutput()


def test_export_vtk_read_by_vtk(run, tmp_path):
    from vtkmodules.util.numpy_support import vtk_to_numpy

    out = tmp_path / "vtk"
    assert main(["export", str(run["path"]), "--format", "vtk", "-o", str(out)]) == 0
    n = len(run["particles"]["r"])
    for name in ("run.pvd", "run_contacts.pvd"):
        col = ET.parse(out / name).getroot()
        assert col.get("type") == "Collection"
        ds = col.find("Collection").findall("DataSet")
        assert [float(d.get("timestep")) for d in ds] == [fr["time"] for fr in run["frames"]]
        assert all((out / d.get("file")).is_file() for d in ds)
    for k, fr in enumerate(run["frames"]):
        g = _vtu(out / f"run_{k:05d}.vtu")
        assert g.GetNumberOfPoints() == n and g.GetNumberOfCells() == n
        assert {g.GetCellType(c) for c in range(n)} == {1}            # VTK_VERTEX
        np.testing.assert_array_equal(vtk_to_numpy(g.GetPointData().GetArray("T")), fr["T"])
        pts = vtk_to_numpy(g.GetPoints().GetData())
        np.testing.assert_array_equal(pts, np.column_stack([fr["x"], np.zeros(n)]))
        np.testing.assert_array_equal(vtk_to_numpy(g.GetPointData().GetArray("v"))[:, :2],
                                      fr["v"])
        c = fr["contacts"]
        cg = _vtu(out / f"run_contacts_{k:05d}.vtu")
        assert cg.GetNumberOfCells() == len(c["i"])
        if len(c["i"]):
            assert {cg.GetCellType(q) for q in range(len(c["i"]))} == {3}  # VTK_LINE
            ids = [(cg.GetCell(q).GetPointId(0), cg.GetCell(q).GetPointId(1))
                   for q in range(len(c["i"]))]
            assert ids == list(zip(c["i"].tolist(), c["j"].tolist()))
            np.testing.assert_array_equal(vtk_to_numpy(cg.GetCellData().GetArray("fn")),
                                          c["fn"])
    meshio = pytest.importorskip("meshio")                 # and a second reader
    m = meshio.read(out / f"run_{len(run['frames']) - 1:05d}.vtu")
    np.testing.assert_array_equal(m.point_data["T"], run["frames"][-1]["T"])


# ------------------------------------------------------------------------------ LAMMPS
def _lammps_frames(path: Path):
    """Parse a LAMMPS text dump: a list of dicts (time, step, n, box, columns, atoms)."""
    lines = path.read_text().splitlines()
    frames, k = [], 0
    assert lines[:2] == ["ITEM: UNITS", "si"]
    while k < len(lines):
        if lines[k] == "ITEM: TIME":
            fr = dict(time=float(lines[k + 1]))
            assert lines[k + 2] == "ITEM: TIMESTEP"
            fr["step"] = int(lines[k + 3])
            assert lines[k + 4] == "ITEM: NUMBER OF ATOMS"
            n = fr["n"] = int(lines[k + 5])
            assert lines[k + 6].startswith("ITEM: BOX BOUNDS")
            fr["box"] = np.loadtxt(lines[k + 7:k + 10])
            assert lines[k + 10].startswith("ITEM: ATOMS ")
            fr["columns"] = lines[k + 10].split()[2:]
            fr["atoms"] = np.loadtxt(lines[k + 11:k + 11 + n], ndmin=2)
            frames.append(fr)
            k += 11 + n
        else:
            k += 1
    return frames


def test_export_lammps_dump_parses_back(run, tmp_path):
    out = tmp_path / "l"
    assert main(["export", str(run["path"]), "--format", "lammps-dump", "--frames", "1:",
                 "-o", str(out)]) == 0
    got = _lammps_frames(out / "run.lammpstrj")
    sel = run["frames"][1:]
    assert len(got) == len(sel)
    n = len(run["particles"]["r"])
    for fr, d in zip(sel, got):
        assert d["time"] == fr["time"] and d["step"] == fr["step"] and d["n"] == n
        np.testing.assert_array_equal(d["box"][:2].ravel(), fr["walls"])
        col = {c: d["atoms"][:, i] for i, c in enumerate(d["columns"])}
        assert d["columns"][:5] == ["id", "type", "x", "y", "z"]
        np.testing.assert_array_equal(col["id"], np.arange(1, n + 1))
        np.testing.assert_array_equal(col["x"], fr["x"][:, 0])
        np.testing.assert_array_equal(col["y"], fr["x"][:, 1])
        np.testing.assert_array_equal(col["z"], 0.0)
        np.testing.assert_array_equal(col["T"], fr["T"])
        np.testing.assert_array_equal(col["radius"], run["particles"]["r"])
        np.testing.assert_array_equal(col["vx"], fr["v"][:, 0])
        np.testing.assert_array_equal(col["omegaz"], fr["omega"])


# ------------------------------------------------------------------------------ CSV
def test_export_csv_with_units_in_the_header(run, tmp_path):
    out = tmp_path / "c"
    assert main(["export", str(run["path"]), "--format", "csv", "--frames", "-1",
                 "-o", str(out)]) == 0
    k = len(run["frames"]) - 1
    fr = run["frames"][-1]
    path = out / f"run_particles_{k:05d}.csv"
    header = path.read_text().splitlines()[0].split(",")
    assert header[:7] == ["id [1]", "material [1]", "x [m]", "y [m]", "r [m]", "m [kg]", "T [K]"]
    a = np.loadtxt(path, delimiter=",", skiprows=1)
    np.testing.assert_array_equal(a[:, header.index("T [K]")], fr["T"])
    np.testing.assert_array_equal(a[:, header.index("x [m]")], fr["x"][:, 0])
    np.testing.assert_array_equal(a[:, header.index("vy [m/s]")], fr["v"][:, 1])
    path = out / f"run_contacts_{k:05d}.csv"
    header = path.read_text().splitlines()[0].split(",")
    assert header == ["i [1]", "j [1]", "fn [N]", "fd [N]", "ft [N]", "xi [m]", "a [m]",
                      "H [W/K]", "q [W]"]
    c = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    np.testing.assert_array_equal(c[:, 0], fr["contacts"]["i"])
    np.testing.assert_array_equal(c[:, header.index("H [W/K]")], fr["contacts"]["H"])
    w = np.loadtxt(out / f"run_wall_contacts_{k:05d}.csv", delimiter=",", skiprows=1, ndmin=2)
    np.testing.assert_array_equal(w[:, 1], fr["wall_contacts"]["wall"])
    rows = (out / "run_frames.csv").read_text().splitlines()
    assert rows[0].startswith("frame [1],time [s]") and len(rows) == 2
    assert float(rows[1].split(",")[1]) == fr["time"]


# ------------------------------------------------------------------------------ bad input
def _bad_runs(run, tmp):
    text = tmp / "notes.h5"
    text.write_text("not a run file\n")
    half = tmp / "half.h5"
    data = run["path"].read_bytes()
    half.write_bytes(data[:len(data) // 2])
    other = tmp / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "something else"
    return {"missing": (tmp / "missing.h5", "run file not found"),
            "text": (text, "not a readable HDF5 run file"),
            "half": (half, "not a readable HDF5 run file"),
            "other": (other, "not a tpd run file")}


@pytest.mark.parametrize("fmt", ["xdmf", "vtk", "lammps-dump", "csv"])
def test_bad_input_is_exit_2_and_nothing_written(run, tmp_path, fmt, capsys):
    out = tmp_path / "out"
    cases = [([str(p), "--format", fmt], [str(p), words])
             for p, words in _bad_runs(run, tmp_path).values()]
    cases += [([str(run["path"]), "--format", "paraview"], ["--format 'paraview'", "expected"]),
              ([str(run["path"]), "--format", fmt, "--frames", "3:3"], ["selects no frame"]),
              ([str(run["path"]), "--format", fmt, "--frames", "a:b"], ["expected START:STOP"]),
              ([str(run["path"]), "--format", fmt, "--frames", "99"], ["expected START:STOP"])]
    for argv, words in cases:
        capsys.readouterr()
        assert main(["export", *argv, "-o", str(out)]) == 2, argv
        err = capsys.readouterr().err
        assert all(w in err for w in words) and "Traceback" not in err, (argv, err)
        assert not out.exists(), argv


def test_existing_outputs_need_force(run, tmp_path, capsys):
    out = tmp_path / "o"
    argv = ["export", str(run["path"]), "--format", "vtk", "-o", str(out)]
    assert main(argv) == 0
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "exist" in err and "--force" in err and str(out) in err
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    assert main(argv + ["--force"]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(before)   # no temporary left


def test_unwritable_output_folder(run, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert main(["export", str(run["path"]), "--format", "csv", "-o",
                 str(blocker / "sub")]) == 2
    err = capsys.readouterr().err
    assert "cannot write" in err and str(blocker) in err and "Traceback" not in err


# ------------------------------------------------------------------------------ the sidecar hook
def _tiny_run(path: Path, scene_toml: str = "") -> io.RunWriter:
    """A run file written through RunWriter alone (no simulation): 3 particles, one frame."""
    w = io.RunWriter(path)
    w.write_header(dict(n_particles=3, scene_name="tiny"), scene_toml,
                   dict(r=np.full(3, 1e-3), m=np.ones(3), C=np.ones(3),
                        material=np.zeros(3, int), materials=["steel"]), ["heat"])
    w.frame(dict(time=0.0, heat_time=0.0, stage="heat", step=0),
            dict(x=np.array([[1e-3, 1e-3], [3e-3, 1e-3], [5e-3, 1e-3]]),
                 T=np.array([300.0, 310.0, 320.0]), walls=np.array([0, 6e-3, 0, 2e-3])),
            dict(i=np.array([0, 1], np.int32), j=np.array([1, 2], np.int32),
                 **{k: np.array([1.0, 2.0]) for k in ("fn", "fd", "ft", "xi", "a", "H", "q")}),
            None)
    return w


def test_sidecar_failure_only_warns(tmp_path, monkeypatch):
    def broken(*a, **kw):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("tpd_taichi.export.write_xdmf", broken)
    path = tmp_path / "run.h5"
    w = _tiny_run(path)
    with pytest.warns(RuntimeWarning, match="could not write the XDMF sidecar"):
        assert w.close("complete") is None
    with h5py.File(path, "r") as f:
        assert f.attrs["status"] == "complete" and len(f["frames"]) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.h5"]


def test_sidecar_follows_output_xdmf(tmp_path):
    off = tmp_path / "off" / "run.h5"
    _tiny_run(off, "[output]\nxdmf = false\n").close("complete")
    assert off.is_file() and not off.with_suffix(".xdmf").exists()
    on = tmp_path / "on" / "run.h5"
    _tiny_run(on, "[output]\nxdmf = true\n").close("complete")
    _check_items_resolve(on.with_suffix(".xdmf"), on)
