"""Real-time viewer: a Taichi GUI window that shows a running simulation.

Particles are coloured by force (sum of contact normal forces, log scale) while packing and
loading, and by temperature while heating. Keys:

* space: pause / resume      * + / -: simulation speed (chunks of steps per drawn frame)
* c: stress chains           * f: heat-flow arrows
* s: save the frame as PNG   * q or Esc: quit
* v (3-D beds): switch between the mid-depth slice and the orthographic front view

A 3-D bed is shown in the vertical x-z plane through :func:`tpd_taichi.views.planar`.

The window needs a display (X11). Without one, :func:`view` raises :class:`NoDisplay` with a
pointer to headless rendering (``tpd run --render-frames``, ``tpd render``).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from .render import chain_contacts, colormap_lut, heat_flux
from .views import planar


class NoDisplay(RuntimeError):
    """No display to open a window on."""


class _Quit(KeyboardInterrupt):
    """The window was closed (q, Esc): ends the run like Ctrl-C (the run file says so)."""


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY"))


def _rgb_words(lut: np.ndarray, k: np.ndarray) -> np.ndarray:
    c = lut[k].astype(np.uint32)
    return (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]


class Viewer:
    """Window state and drawing. Built by :func:`view`."""

    def __init__(self, sim, width: int = 1200, save_dir: Path | None = None,
                 exit_at_end: bool = False, view: str = "slice"):
        import taichi as ti

        self.sim = sim
        W, H = sim.bed.width, sim.bed.height
        self.extent = max(W, H)
        h = int(round(width * H / W))
        if h > 900:
            width, h = int(round(900 * W / H)), 900
        self.res = (int(width), max(h, 100))
        self.scale_px = self.res[0] / W  # px per m
        self.gui = ti.GUI(f"tpd view: {sim.scene.name}", res=self.res, background_color=0xFFFFFF,
                          fast_gui=False)
        self.lut_T = colormap_lut("inferno")
        self.lut_F = colormap_lut("viridis")
        self.paused = False
        self.speed = 1          # chunks of steps per drawn frame
        self.delay = 0.0        # s of sleep per frame when slower than one chunk a frame
        self.chains = False
        self.flux = False
        self.save_dir = Path(save_dir) if save_dir else \
            Path(sim.scene.output["directory"]) / sim.scene.name
        self.saved = 0
        self.frames = 0
        self.ticks = 0
        self.t0 = time.perf_counter()
        self.exit_at_end = exit_at_end
        self.heating = False
        self._save = False
        self._pos = None
        self._radius = max(float(np.mean(sim.bed.r)) * self.scale_px, 1.0)
        self.view = view        # 3-D: "slice" or "front"

    # ------------------------------------------------------------------ input
    def handle_events(self) -> None:
        ti_gui = self.gui
        for e in ti_gui.get_events(ti_gui.PRESS):
            k = e.key
            if k in ("q", ti_gui.ESCAPE):
                raise _Quit
            if k == ti_gui.SPACE:
                self.paused = not self.paused
            elif k in ("+", "=", "KP_Add"):
                if self.delay > 0:
                    self.delay = self.delay / 2 if self.delay > 0.02 else 0.0
                else:
                    self.speed = min(self.speed * 2, 1024)
            elif k in ("-", "KP_Subtract"):
                if self.speed > 1:
                    self.speed //= 2
                else:
                    self.delay = min(max(self.delay * 2, 0.02), 0.64)
            elif k == "c":
                self.chains = not self.chains
            elif k == "f":
                self.flux = not self.flux
            elif k == "s":
                self._save = True
            elif k == "v" and self.sim.dim == 3:
                self.view = "front" if self.view == "slice" else "slice"
        if not ti_gui.running:
            raise _Quit

    # ------------------------------------------------------------------ drawing
    def draw(self, status: str) -> None:
        sim = self.sim
        gui = self.gui
        e = sim.engine
        frozen = sim._mode == ("frozen",)
        scale = np.array([sim.bed.width, sim.bed.height])
        need_contacts = self.chains or self.flux or not self.heating
        c = sim.contacts() if need_contacts else None
        radius = self._radius
        index = None
        if sim.dim == 3:  # the planar view: its rows, their radii and the contacts among them
            fr = planar(dict(x=e.pull("motion")["x"], r=sim.bed.r, T=e.pull("heat")["T"],
                             contacts=c, box=sim.bed.extent), self.view)
            p = {"x": fr["x"], "T": fr["T"], "r": fr["r"]}
            index = fr["index"]
            pos = p["x"] / scale
            radius = np.maximum(p["r"] * self.scale_px, 0.5)
            c3, c = c, fr.get("contacts")
        else:
            if not (frozen and self._pos is not None):  # a frozen bed does not move
                self._pos = e.pull("motion")["x"] / scale
            pos = self._pos
            p = {"x": pos * scale, "T": e.pull("heat")["T"], "r": sim.bed.r}
        if self.heating:
            lo, hi = sim.T_bounds
            k = np.clip((p["T"] - lo) / max(hi - lo, 1e-300) * 255, 0, 255).astype(np.int64)
            colors = _rgb_words(self.lut_T, k)
            legend = f"T {lo:.4g}..{hi:.4g} K"
        else:
            load = np.zeros(sim.n)
            cl = c3 if index is not None else c
            if cl is not None and len(cl["fn"]):
                np.add.at(load, cl["i"], cl["fn"])
                np.add.at(load, cl["j"], cl["fn"])
            if index is not None:
                load = load[index]
            top = load.max() if len(load) else 0.0
            k = (np.clip(np.log10(np.maximum(load, top * 1e-4) / top) / 4 + 1, 0, 1) * 255) \
                .astype(np.int64) if top > 0 else np.zeros(len(load), np.int64)
            colors = _rgb_words(self.lut_F, k)
            legend = f"force: log scale, max {top:.3g} N"
        gui.circles(pos, radius=radius, color=colors)
        if self.chains and c is not None:
            idx = chain_contacts({"contacts": c})
            if len(idx):
                gui.lines(pos[c["i"][idx]], pos[c["j"][idx]], radius=1.5, color=0x202020)
        if self.flux:
            frame = {"x": p["x"], "contacts": c,
                     "wall_contacts": sim.wall_contacts() if index is None else None}
            _, J, _ = heat_flux(frame)
            mag = np.linalg.norm(J, axis=1)
            if mag.max() > 0:
                d = J / mag.max() * 3 * 2 * np.mean(p["r"]) / np.array([sim.bed.width,
                                                                      sim.bed.height])
                keep = mag > 1e-3 * mag.max()
                gui.arrows(pos[keep], d[keep], radius=1, color=0x1f77b4)
        fps = self.frames / max(time.perf_counter() - self.t0, 1e-9)
        where = f"   {self.view} (v)" if index is not None else ""
        gui.text(f"{status}   {legend}{where}   speed x{self.speed}"
                 f"{' slow' if self.delay else ''}{'  PAUSED' if self.paused else ''}   "
                 f"{fps:.0f} fps", pos=(0.01, 0.99), font_size=16, color=0x000000)
        target = None
        if self._save:
            self.save_dir.mkdir(parents=True, exist_ok=True)
            target = str(self.save_dir / f"view_{self.saved:05d}.png")
            self.saved += 1
            self._save = False
        gui.show(target)
        if target:
            print(f"saved {target}", flush=True)
        self.frames += 1

    def _status(self, st) -> str:
        sim = self.sim
        return f"{st.name}: t = {sim.time:.4g} s" + (f", heating {sim.heat_time:.4g} s"
                                                      if sim.heat_time > 0 else "")

    def tick(self, sim, st) -> None:
        """Called by the simulation after each chunk of steps."""
        self.heating = st.kind == "heat"
        self.ticks += 1
        if self.ticks % self.speed:
            return
        self.handle_events()
        self.draw(self._status(st))
        while self.paused:
            self.handle_events()
            self.draw(self._status(st))
        if self.delay:
            time.sleep(self.delay)

    def hold(self) -> None:
        """After the last stage: keep showing the final state until q (or exit_at_end)."""
        st = self.sim.scene.stages[-1] if self.sim.scene.stages else None
        status = (self._status(st) if st else "") + "   done (q to quit)"
        while not self.exit_at_end:
            self.handle_events()
            self.draw(status)


def view(scene, arch: str = "cpu", threads=None, width: int = 1200, save_dir=None,
         exit_at_end: bool = False, max_steps=None) -> dict:
    """Open a window and run the scene's stages live. Returns a summary (frames, fps, saved).

    Raises:
        NoDisplay: no X display (use ``tpd run --render-frames`` or ``tpd render`` instead).
    """
    if not has_display():
        raise NoDisplay("no display: DISPLAY is not set, so no window can open. Render "
                        "images headless instead: `tpd run SCENE --render-frames` (PNG per "
                        "frame) or `tpd render RUN.h5 [--movie OUT.mp4]`")
    from .simulation import Simulation

    sim = Simulation(scene, arch=arch, threads=threads, max_steps=max_steps)
    v = Viewer(sim, width=width, save_dir=save_dir, exit_at_end=exit_at_end)
    sim.on_tick(v.tick)
    try:
        for st in scene.stages:
            sim.run_stage(st.name)
        v.hold()
    except _Quit:
        pass
    finally:
        v.gui.close()
    wall = time.perf_counter() - v.t0
    return dict(frames=v.frames, fps=v.frames / max(wall, 1e-9), saved=v.saved,
                time=sim.time, steps=sim.steps)
