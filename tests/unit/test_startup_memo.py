"""runtime's memo of Taichi's source look-ups returns each function's own source."""

import importlib.util
import sys
from pathlib import Path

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


def _contexts():
    """(ctx, tree) as Taichi builds them for every Taichi function and kernel of the package
    (its own source look-up: the lines, filled as Taichi fills them, and their indent)."""
    import ast
    import textwrap
    import types

    import tpd_taichi

    pkg = Path(tpd_taichi.__file__).parent
    for path in sorted(pkg.glob("*.py")):
        src_all = path.read_text().splitlines()
        tree = ast.parse("\n".join(src_all))
        for node in ast.walk(tree):
            if not isinstance(node, ast.FunctionDef):
                continue
            names = {ast.unparse(d).split("(")[0] for d in node.decorator_list}
            if not names & {"ti.func", "ti.kernel", "ti.real_func"}:
                continue
            first = min([d.lineno for d in node.decorator_list] + [node.lineno])
            src = [textwrap.fill(ln, tabsize=4, width=9999)
                   for ln in src_all[first - 1:node.end_lineno]]
            indent = len(src[0]) - len(src[0].lstrip())
            sub = ast.parse(textwrap.dedent("\n".join(src)))
            ctx = types.SimpleNamespace(file=str(path), lineno_offset=first - 1, indent=indent,
                                        src=src, func=types.SimpleNamespace(
                                            func=types.SimpleNamespace(__name__=node.name)))
            yield ctx, sub


def test_position_strings_equal_taichis_own_for_every_node_of_the_package():
    """The fast position strings are Taichi's, character for character: every statement
    and expression of every kernel and Taichi function here, and lines made to trip
    textwrap (trailing spaces, a tab, a Unicode space, a line past 80 columns, no carets)."""
    import ast
    import types

    from taichi.lang.ast.ast_transformer_utils import ASTTransformerContext

    runtime.init("cpu")
    fast = ASTTransformerContext.get_pos_info
    orig = fast._tpd_orig
    nodes = direct = 0
    for ctx, tree in _contexts():
        for node in ast.walk(tree):
            if isinstance(node, (ast.stmt, ast.expr)):
                assert fast(ctx, node) == orig(ctx, node), (ctx.file, node.lineno)
                nodes += 1
                line = ctx.src[node.lineno - 1]
                direct += (node.lineno == node.end_lineno and len(line) <= 80
                           and ctx.indent + node.end_col_offset <= 80 and line.isprintable())
    assert nodes > 5000 and direct > nodes // 2   # most nodes take the written-out branch
    odd = ["x = a + b   ", "x = a +\tb", "x = a +\u00a0b", "y = " + "a + " * 30 + "b", "   ",
           "é = 1"]
    for k, line in enumerate(odd):   # a file each: the memo's key has no line text
        ctx = types.SimpleNamespace(file=f"odd_{k}.py", lineno_offset=0, indent=0, src=[line],
                                    func=types.SimpleNamespace(
                                        func=types.SimpleNamespace(__name__="g")))
        for a, b in ((0, 1), (2, 2), (3, 1), (4, len(line)), (len(line), len(line))):
            node = types.SimpleNamespace(lineno=1, end_lineno=1, col_offset=a,
                                         end_col_offset=b, body=None)
            assert fast(ctx, node) == orig(ctx, node), (line, a, b)


def test_a_function_shared_by_its_call_sites_translates_as_if_parsed_afresh():
    """The memo shares one parsed tree among all call sites of an inlined ti.func: a
    function translated inside its own translation (static recursion) gets a tree of its
    own (sharing would overwrite the outer node results: 30 instead of 60), and the
    receiver Taichi records on a tensor method call (node.caller) does not leak into the
    next call site, where the same attribute is an object's own method."""
    import taichi as ti

    runtime.init("cpu")

    @ti.func
    def tri(n: ti.template()):
        r = 0.0
        if ti.static(n > 0):
            r = n * 10.0 + tri(n - 1)
        return r

    @ti.data_oriented
    class Scale:
        @ti.func
        def dot(self, v):
            return 2.0 * v[0]

    @ti.func
    def dot_of(a: ti.template(), b):
        return a.dot(b)

    sc = Scale()

    @ti.kernel
    def k() -> ti.f64:
        v = ti.Vector([1.0, 2.0])
        return tri(3) + dot_of(v, v) + dot_of(sc, v)   # 60 + 5 + 2

    assert k() == 67.0
