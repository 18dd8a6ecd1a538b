"""Taichi's CPU worker threads are bound one per CPU (runtime.pin_cpu_workers), and only they:
in a process allowed two CPUs with two worker threads, the threads that run a parallel loop
afterwards are exactly the pinned ones, each on a CPU of its own, also with a Python thread
busy meanwhile (Taichi's version check is one), and TPD_PIN_THREADS=0 leaves every thread
free."""

import os
import subprocess
import sys
import textwrap

import pytest

CPUS = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []

PROBE = textwrap.dedent("""
    import json, os, sys, threading
    os.sched_setaffinity(0, [int(c) for c in sys.argv[1].split(",")])  # two CPUs, two workers
    import numpy as np
    import taichi as ti
    from tpd_taichi import runtime
    runtime.init("cpu", threads=2)
    if os.environ.get("PROBE_BUSY_THREAD") == "1":  # a Python thread burning CPU meanwhile
        def busy():
            while True:
                sum(range(1000))
        threading.Thread(target=busy, daemon=True).start()
    pinned = runtime.pin_cpu_workers()

    def cpu_ns():  # a thread that ends meanwhile (Taichi's version check) is left out
        out = {}
        for t in os.listdir("/proc/self/task"):
            try:
                with open(f"/proc/self/task/{t}/schedstat") as f:
                    out[int(t)] = int(f.read().split()[0])
            except OSError:
                pass
        return out

    def cpus_of(t):
        try:
            return sorted(os.sched_getaffinity(t))
        except OSError:
            return []

    @ti.kernel
    def load(out: ti.types.ndarray()):
        for t in range(64 * 512):
            if t % 512 == 0:
                acc = 0.0
                for q in range(20000):
                    acc += ti.sin(q * 1e-3 + t)
                out[t // 512] = acc

    out = np.zeros(64)
    load(out)
    ran = set()
    for _ in range(3):
        b = cpu_ns(); load(out); a = cpu_ns()
        python = {t.native_id for t in threading.enumerate()}  # not Taichi's workers
        ran |= {t for t in a if t not in python and a[t] > b.get(t, a[t])}
    bound = {t: cpus_of(t) for t in cpu_ns()}
    print(json.dumps(dict(pinned=pinned, ran=sorted(ran),
                          single={str(t): c for t, c in bound.items() if len(c) == 1})))
""")


def probe(tmp_path, env_extra: dict) -> dict:
    import json

    script = tmp_path / "probe.py"  # a file: Taichi reads a kernel's source from it
    script.write_text(PROBE)
    env = dict(os.environ, **env_extra)
    two = ",".join(str(c) for c in CPUS[:2])
    p = subprocess.run([sys.executable, str(script), two], capture_output=True, text=True,
                       env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(len(CPUS) < 2 or not os.path.exists("/proc/self/task"),
                    reason="needs 2 CPUs and Linux's /proc")
def test_the_workers_that_run_kernels_are_pinned_one_per_cpu(tmp_path):
    d = probe(tmp_path, {"TPD_PIN_THREADS": "1"})   # whatever the calling shell set
    assert d["pinned"] == CPUS[:2]
    single = {int(t): c for t, c in d["single"].items()}
    assert len(single) == 2 and sorted(c[0] for c in single.values()) == CPUS[:2]
    assert set(d["ran"]) <= set(single), "a thread that ran the loop was not pinned"
    assert d["ran"], "no worker thread ran the parallel loop"


@pytest.mark.skipif(len(CPUS) < 2 or not os.path.exists("/proc/self/task"),
                    reason="needs 2 CPUs and Linux's /proc")
def test_a_busy_python_thread_is_not_taken_for_a_worker(tmp_path):
    """A Python thread that runs while the workers are told apart (Taichi's version-check
    thread, at every start on a machine without network) is not a Taichi worker: the
    pinning still binds the two workers, and only them."""
    d = probe(tmp_path, {"TPD_PIN_THREADS": "1", "PROBE_BUSY_THREAD": "1"})
    assert d["pinned"] == CPUS[:2]
    single = {int(t): c for t, c in d["single"].items()}
    assert len(single) == 2 and sorted(c[0] for c in single.values()) == CPUS[:2]


@pytest.mark.skipif(len(CPUS) < 2 or not os.path.exists("/proc/self/task"),
                    reason="needs 2 CPUs and Linux's /proc")
def test_pinning_can_be_switched_off(tmp_path):
    d = probe(tmp_path, {"TPD_PIN_THREADS": "0"})
    assert d["pinned"] == [] and d["single"] == {}
