"""Taichi runtime: the only place that calls ``ti.init``.

The CLI, the Python API (``Simulation``) and the test suite all go through :func:`init`.
Taichi is initialised once per process with f64 as the default float (temperatures and
heat sums must be f64: a per-step change of 5e-6 K at 300 K is below f32 resolution).
Asking for a different arch or thread count later re-initialises Taichi, which invalidates
any Simulation built before; that is reported as a warning.
"""

from __future__ import annotations

import contextlib
import io
import warnings

ARCHES = ("cpu", "cuda", "vulkan", "gpu")
CPU_ARCHES = ("x64", "arm64")   # the arch names Taichi reports for its CPU backend

_state: dict = {"arch": None, "threads": None, "generation": 0}


def generation() -> int:
    """A counter bumped by every (re-)initialisation and reset: objects holding Taichi fields
    can tell whether their fields still exist."""
    return _state["generation"]


def _forget_fields() -> None:
    _state["generation"] += 1
    import sys

    eng = sys.modules.get("tpd_taichi.engine")
    if eng is not None:
        eng.clear_pool()


def init(arch: str = "cpu", threads: int | None = None, offline_cache: bool = True,
         debug: bool = False) -> str:
    """Initialise Taichi once (idempotent for the same settings).

    Args:
        arch: "cpu" (default), "cuda", "vulkan" or "gpu" (Taichi picks a GPU backend).
        threads: CPU threads for the CPU backend (None: all cores).
        offline_cache: keep compiled kernels on disk between processes (saves JIT time).
        debug: Taichi debug mode (bounds checks; slow).

    Returns:
        The arch Taichi actually runs on, as a string (e.g. "x64", "cuda").
    """
    import taichi as ti

    if arch not in ARCHES:
        raise ValueError(f"unknown arch {arch!r}; expected one of {', '.join(ARCHES)}")
    key = (arch, threads, offline_cache, debug)
    if _state["arch"] is not None:
        if _state.get("key") == key:
            return _state["arch"]
        warnings.warn("re-initialising Taichi with new settings; earlier Simulations are invalid",
                      RuntimeWarning, stacklevel=2)
    ti_arch = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan, "gpu": ti.gpu}[arch]
    kwargs = dict(arch=ti_arch, default_fp=ti.f64, default_ip=ti.i32, offline_cache=offline_cache,
                  debug=debug, log_level=ti.WARN, random_seed=0)
    if threads is not None:
        kwargs["cpu_max_num_threads"] = int(threads)
    _memoise_source_positions()
    _memoise_sources()
    _forget_fields()
    with contextlib.redirect_stdout(io.StringIO()):  # ti.init prints its arch; we report it
        ti.init(**kwargs)
    real = str(ti.lang.impl.current_cfg().arch).split(".")[-1]
    if arch in ("cuda", "vulkan", "gpu") and real in CPU_ARCHES:
        warnings.warn(f"arch {arch!r} is not available here; Taichi fell back to the CPU",
                      RuntimeWarning, stacklevel=2)
    _state.update(arch=real, threads=threads, key=key, pinned=None)
    return real


def _memoise_source_positions() -> None:
    """Memoise Taichi's per-node source-position strings (a start-up cost, not a behaviour).

    Taichi 1.7 formats a caret-annotated source excerpt (``textwrap``) for every AST node of
    every kernel it translates, even when the compiled kernel then comes from the offline
    cache: about a third of the Python-side cost of translating a kernel. For a node on one
    line that fits Taichi's 80 columns (most nodes) the string is written out directly (the
    line, its carets); otherwise it depends only on the function's source and the node's
    position, so it is computed once per position and reused (the same fix as
    Genesis-Embodied-AI/quadrants#858). The strings, hence Taichi's messages and cache keys,
    are unchanged (tests/unit/test_startup_memo.py compares every node of every kernel of
    this package). Skipped if Taichi's internals moved.
    """
    try:
        from taichi.lang.ast.ast_transformer_utils import ASTTransformerContext
    except ImportError:  # pragma: no cover - a Taichi without this class
        return
    orig = getattr(ASTTransformerContext, "get_pos_info", None)
    if orig is None or getattr(orig, "_tpd_memo", False):
        return
    memo: dict = {}

    def get_pos_info(self, node):
        ln = node.lineno
        if ln == node.end_lineno:  # most nodes: the string written out, no wrapping needed
            line = self.src[ln - 1]
            a, b = self.indent + node.col_offset, self.indent + node.end_col_offset
            # Taichi wraps the line and its caret line at 80 columns (textwrap), which for
            # lines that fit and hold no whitespace but spaces (isprintable: no tab, no
            # control or Unicode space) only drops their trailing spaces
            if len(line) <= 80 and b <= 80 and line.isprintable():
                head = (f'File "{self.file}", line {ln + self.lineno_offset}, '
                        f'in {self.func.func.__name__}:\n')
                code = line.rstrip(" ")
                if not code:
                    return head + "\n\n"
                if b <= a:   # no carets: an empty hint line, and zip() pairs nothing
                    return head
                return f"{head}{code}\n{' ' * a}{'^' * (b - a)}\n"
        body = getattr(node, "body", None)
        key = (self.file, self.lineno_offset, self.func.func.__name__, self.indent,
               type(node).__name__, node.lineno, node.end_lineno, node.col_offset,
               node.end_col_offset, body[0].lineno if isinstance(body, list) and body else None)
        s = memo.get(key)
        if s is None:
            s = memo[key] = orig(self, node)
        return s

    get_pos_info._tpd_memo = True
    get_pos_info._tpd_orig = orig   # for the test that compares the two
    ASTTransformerContext.get_pos_info = get_pos_info


def _memoise_sources() -> None:
    """Memoise the source look-ups behind Taichi's translation of each function (a start-up
    cost, not a behaviour).

    Taichi 1.7 translates a ``@ti.func`` anew at every call site of every kernel it compiles,
    and each time it asks ``inspect`` for the function's file and source lines (tokenising the
    file's text to find the function's block) and re-fills every source line with
    ``textwrap.fill``: about 700 look-ups and 16 000 fills for the quickstart's kernels, a
    quarter of a second of a warm-cache start-up. A function's source does not change while
    the process runs (the assumption ``inspect``'s own line cache makes), so each result is
    computed once per code object (by identity: two files can hold equal code objects) or
    line and reused: the parsed trees, hence the kernels and their cache keys, are the same.
    Skipped if Taichi's internals moved.
    """
    try:
        import ast
        import functools
        import inspect
        import textwrap
        import types

        from taichi.lang import kernel_impl
        from taichi.lang.ast import checkers
    except ImportError:  # pragma: no cover - a Taichi without these modules
        return
    if getattr(kernel_impl.getsourcelines, "_tpd_memo", False):
        return
    if not all(hasattr(m, n) for m in (kernel_impl, checkers)
               for n in ("getsourcefile", "getsourcelines")) \
            or getattr(kernel_impl, "textwrap", None) is not textwrap \
            or getattr(kernel_impl, "ast", None) is not ast \
            or not callable(getattr(kernel_impl, "transform_tree", None)):
        return

    def memo(fn, unwrap: bool):
        table: dict = {}  # id(code) -> (code, result): equal code objects of two files differ

        def wrapped(obj):
            # getsourcelines follows __wrapped__ (getsourcefile does not): key on what it reads
            code = getattr(inspect.unwrap(obj) if unwrap else obj, "__code__", None)
            if code is None:  # not a plain function: no memo
                return fn(obj)
            hit = table.get(id(code))
            if hit is None or hit[0] is not code:
                hit = table[id(code)] = (code, fn(obj))
            r = hit[1]
            return (list(r[0]), r[1]) if isinstance(r, tuple) else r

        wrapped._tpd_memo = True
        return wrapped

    lines = memo(kernel_impl.getsourcelines, unwrap=True)
    files = memo(kernel_impl.getsourcefile, unwrap=False)
    class _Proxy(types.ModuleType):  # a module with some functions replaced, the rest its own
        def __init__(self, module, **replaced):
            super().__init__(module.__name__)
            self._module = module
            self.__dict__.update(replaced)

        def __getattr__(self, name):
            return getattr(self._module, name)

    trees = _AST_MEMO  # source text -> (tree, its Attribute nodes)
    busy: set = set()  # ids of the trees being translated now
    inline = [False]  # parse() is serving an inlined ti.func's translation

    def parse(source, *args, **kw):
        # An inlined ti.func's tree, parsed once per source text. Its translation writes
        # into the tree each node's result (node.ptr, always set before it is read: the way
        # a static loop's body, one tree, is translated once per iteration), the emptied
        # decorator list, and on an Attribute node whose receiver is a tensor the receiver
        # (node.caller, which Taichi never clears: cleared here before the tree is reused).
        # A tree being translated (a function translated inside its own translation) is not
        # shared: that call gets a tree of its own. A kernel's (or real function's)
        # translation empties its argument list: parsed afresh each time.
        if args or kw or not inline[0]:
            return ast.parse(source, *args, **kw)
        hit = trees.get(source)
        if hit is None:
            t = ast.parse(source)
            hit = trees[source] = (t, [n for n in ast.walk(t) if isinstance(n, ast.Attribute)])
        t, attrs = hit
        if id(t) in busy:
            return ast.parse(source)
        for n in attrs:
            n.__dict__.pop("caller", None)
        return t

    transform = kernel_impl.transform_tree

    def transform_tree(tree, ctx):
        shared = id(tree) in busy
        busy.add(id(tree))
        try:
            return transform(tree, ctx)
        finally:
            if not shared:
                busy.discard(id(tree))

    tree_and_ctx = kernel_impl._get_tree_and_ctx

    def get_tree_and_ctx(self, *args, is_kernel=True, is_real_function=False, **kw):
        inline[0] = not (is_kernel or is_real_function)
        try:
            return tree_and_ctx(self, *args, is_kernel=is_kernel,
                                is_real_function=is_real_function, **kw)
        finally:
            inline[0] = False

    pure = functools.lru_cache(maxsize=None)  # fill and dedent: text in, text out
    for m in (kernel_impl, checkers):
        m.getsourcelines, m.getsourcefile = lines, files
    kernel_impl.textwrap = _Proxy(textwrap, fill=pure(textwrap.fill),
                                  dedent=pure(textwrap.dedent))
    kernel_impl.ast = _Proxy(ast, parse=parse)
    kernel_impl._get_tree_and_ctx = get_tree_and_ctx
    kernel_impl.transform_tree = transform_tree


_AST_MEMO: dict = {}  # the parsed trees of _memoise_sources (emptied by reset)


def reset() -> None:
    """Drop Taichi's whole state (every field, kernel and SNode tree; Simulations built before
    are invalid) so that the next :func:`init` starts fresh. The test suite calls it between
    test modules: Taichi's LLVM backend holds a limited number of SNode trees per process, and
    hundreds of Simulations in one process would otherwise exhaust it."""
    import taichi as ti

    if _state["arch"] is not None:
        ti.reset()
    _AST_MEMO.clear()  # its trees hold the last translation's results (Exprs, objects)
    _forget_fields()
    _state.update(arch=None, threads=None, key=None, pinned=None)


def pin_cpu_workers() -> list[int]:
    """Bind each of Taichi's CPU worker threads to a CPU of its own, once per initialisation;
    returns the CPUs used ([] when not pinned).

    Why: Taichi hands a parallel loop to a pool of worker threads that sleep between loops,
    and Linux is free to wake both on one CPU. On this project's 2-core VM a loop of two
    equal blocks (the half list's sweep phases have two) then ran one block after the
    other: two 3 ms blocks took 5-6 ms in half of 20 launches, 2.5-3.0 ms in all 20 with
    the workers pinned; a profile of the 3-D coupled step showed one worker doing a whole
    sweep phase while the other slept; the 20k 3-D step (2 threads) took 15-45 % less wall
    time pinned in five alternating runs of each (December 2026). Pinning is what
    ``OMP_PROC_BIND`` or MPI's ``--bind-to core`` do for other codes.

    It is skipped (returns []) unless the CPU backend runs 2 or more worker threads, one
    for each CPU the process may run on (its affinity mask, e.g. under taskset: several
    processes with fewer threads than CPUs, a sweep's workers, are left to the scheduler
    rather than all bound to the same first CPUs), ``TPD_PIN_THREADS`` is not ``0``, Linux's
    ``/proc/self/task`` is there, and the workers can be told apart: they are the threads
    whose CPU time (schedstat) grows while a short parallel loop runs, Python's own threads
    left out (Taichi's version check runs one at import, at every start on a machine without
    network: it was taken for a worker, and the pinning skipped, in one test run of 25
    December 2026). The calling thread (which runs serial kernels) is never bound; a bind
    that fails part way is undone.
    """
    import os
    import threading

    if _state.get("pinned") is not None:
        return _state["pinned"]
    _state["pinned"] = []
    if not on_cpu() or os.environ.get("TPD_PIN_THREADS") == "0":
        return []
    if not hasattr(os, "sched_setaffinity") or not os.path.isdir("/proc/self/task"):
        return []
    import taichi as ti

    cpus = sorted(os.sched_getaffinity(0))
    nthreads = int(ti.lang.impl.current_cfg().cpu_max_num_threads)  # the pool's size
    if nthreads < 2 or len(cpus) != nthreads:
        return []

    def cpu_ns() -> dict:
        out = {}
        for t in os.listdir("/proc/self/task"):
            try:
                with open(f"/proc/self/task/{t}/schedstat") as f:
                    out[int(t)] = int(f.read().split()[0])
            except (OSError, ValueError, IndexError):
                pass
        return out

    import numpy as np

    kernel, out = _spin_kernel(), np.zeros(1)
    kernel(2 * nthreads, 1, out)  # compiled (or loaded) and the workers started
    # Taichi's workers are not Python threads: a Python thread that runs meanwhile (this
    # one, Taichi's version check at import, a user's; threading.enumerate() lists them all)
    # is none of them; those seen before or after any launch are left out (one may end in
    # between)
    python: set = set()
    workers: set = set()
    for _ in range(4):  # a few launches, should a worker's time not register in one
        python |= {t.native_id for t in threading.enumerate()}
        before = cpu_ns()
        kernel(8 * nthreads, 20000, out)  # 8 chunks of about 0.2 ms per worker
        after = cpu_ns()
        python |= {t.native_id for t in threading.enumerate()}
        workers |= {t for t in after if after[t] > before.get(t, after[t])}
        workers -= python
        if len(workers) >= nthreads:
            break
    if len(workers) != nthreads:  # other threads ran too, or a worker never did: leave it
        return []
    saved = {}
    try:
        for c, t in zip(cpus, sorted(workers)):
            saved[t] = os.sched_getaffinity(t)
            os.sched_setaffinity(t, {c})
    except OSError:  # a thread gone, or not allowed: leave every thread as it was
        for t, mask in saved.items():
            try:
                os.sched_setaffinity(t, mask)
            except OSError:
                pass
        return []
    _state["pinned"] = cpus[:nthreads]
    return _state["pinned"]


def _spin_kernel():
    """A parallel loop of ``chunks`` chunks (one per 512 iterations, Taichi's CPU grain),
    each ``work`` sine evaluations, their sum written to ``out[0]``: the calibration load of
    :func:`pin_cpu_workers`."""
    import taichi as ti

    k = _state.get("spin")
    if k is not None and k[0] == _state["generation"]:
        return k[1]

    def spin(chunks, work, out):
        total = 0.0
        for t in range(chunks * 512):
            if t % 512 == 0:
                acc = 0.0
                for q in range(work):
                    acc += ti.sin(q * 1e-3 + t)
                total += acc
        out[0] = total

    # the annotations as objects (this module's are strings: from __future__ import annotations)
    spin.__annotations__ = {"chunks": ti.i32, "work": ti.i32, "out": ti.types.ndarray()}
    spin = ti.kernel(spin)
    _state["spin"] = (_state["generation"], spin)
    return spin


def current_arch() -> str | None:
    """The arch Taichi runs on, or None when not initialised."""
    return _state["arch"]


def on_cpu() -> bool:
    """Whether Taichi runs on its CPU backend (False before initialisation)."""
    return _state["arch"] in CPU_ARCHES
