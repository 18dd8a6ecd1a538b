"""runtime's memo of Taichi's source look-ups returns each function's own source."""

import importlib.util
import sys

from taichi.lang import kernel_impl

from tpd_taichi import runtime


def _load(path, name):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_equal_functions_of_two_files_keep_their_own_source(tmp_path):
    """Two files with the same function at the same line (only a comment differs): CPython's
    code objects compare equal, and the memo must still give each its own file and lines."""
    runtime.init("cpu")
    assert getattr(kernel_impl.getsourcelines, "_tpd_memo", False)
    mods = []
    for k, note in enumerate(("first", "second")):
        p = tmp_path / f"memo_mod_{k}.py"
        p.write_text(f"def helper(x):  # {note}\n    return x + 1\n")
        mods.append(_load(p, f"memo_mod_{k}"))
    assert mods[0].helper.__code__ == mods[1].helper.__code__   # the trap
    for k, (mod, note) in enumerate(zip(mods, ("first", "second"))):
        for _ in range(2):  # the second call is served by the memo
            lines, start = kernel_impl.getsourcelines(mod.helper)
            assert note in lines[0] and start == 1
            assert kernel_impl.getsourcefile(mod.helper).endswith(f"memo_mod_{k}.py")
    lines.append("changed by the caller")  # a caller's edit never reaches the memo
    assert len(kernel_impl.getsourcelines(mods[1].helper)[0]) == 2
