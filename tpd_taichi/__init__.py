"""tpd_taichi: Thermal Particle Dynamics (DEM + contact conduction) in Taichi.

Vargas & McCarthy, "Heat conduction in granular materials", AIChE J. 47(5):1052-1059, 2001,
doi:10.1002/aic.690470511. Importing the package does not initialise Taichi or allocate fields;
:class:`Simulation` does (through :mod:`tpd_taichi.runtime`).

Public API: :func:`load_scene`, :class:`Scene`, :class:`Simulation`, :func:`run`,
:class:`SceneError`, :class:`SimulationError`, :func:`open_run` (read a run file: a
:class:`~tpd_taichi.io.RunFile`) and :func:`export_run` (``tpd export``).
"""

__version__ = "0.1.0"

import os as _os

_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")  # quiet import of taichi

from .scene import Scene, SceneError, load_scene  # noqa: E402


def __getattr__(name):  # lazy: Simulation imports taichi
    if name in ("Simulation", "SimulationError"):
        from . import simulation

        return getattr(simulation, name)
    if name in ("open_run", "RunFile"):
        from . import io

        return getattr(io, name)
    if name == "export_run":
        from .export import export_run

        return export_run
    raise AttributeError(name)


def run(scene, output=None, **kwargs):
    """Build a Simulation for ``scene`` (a Scene or a path), run all stages, return it."""
    from .simulation import Simulation

    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    sim = Simulation(scene, output=output, **kwargs)
    sim.run()
    return sim


__all__ = ["Scene", "SceneError", "Simulation", "SimulationError", "load_scene", "run",
           "open_run", "RunFile", "export_run", "__version__"]
