"""``python/farnav/_core.pyi`` describes the built extension exactly: same public names, same
members per class, same parameter names (and plain defaults), and a docstring for each."""

import ast
import inspect
from pathlib import Path

import pytest

_core = pytest.importorskip("farnav._core", reason="the Rust extension is not built")

STUB = Path(__file__).resolve().parents[1] / "python" / "farnav" / "_core.pyi"
DUNDERS_KEPT = {"__init__", "__len__"}


def _public(name):
    return not name.startswith("_") or name in DUNDERS_KEPT or name == "__version__"


def _stub_tree():
    return ast.parse(STUB.read_text(encoding="utf-8"))


def _top_level(tree):
    names = {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names[node.name] = node
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names[node.target.id] = node
        elif isinstance(node, ast.Assign):
            for t in node.targets:
                if isinstance(t, ast.Name):
                    names[t.id] = node
    return {n: v for n, v in names.items() if _public(n)}


def _params(fn: ast.FunctionDef):
    a = fn.args
    return [p.arg for p in a.posonlyargs + a.args + a.kwonlyargs]


def _stub_defaults(fn: ast.FunctionDef):
    a = fn.args
    positional = a.posonlyargs + a.args
    out = {}
    for p, d in zip(positional[len(positional) - len(a.defaults):], a.defaults):
        out[p.arg] = d
    for p, d in zip(a.kwonlyargs, a.kw_defaults):
        if d is not None:
            out[p.arg] = d
    return out


def _runtime_params(obj, drop_self):
    names = list(inspect.signature(obj).parameters)
    if drop_self and names and names[0] == "self":
        names = names[1:]
    return names


def _check_defaults(stub_fn, runtime_obj, where):
    runtime = inspect.signature(runtime_obj).parameters
    for name, node in _stub_defaults(stub_fn).items():
        assert name in runtime, f"{where}: stub default for unknown parameter {name}"
        default = runtime[name].default
        assert default is not inspect.Parameter.empty, f"{where}: {name} has no runtime default"
        if default is not Ellipsis:  # pyo3 shows non-literal defaults (tuples) as `...`
            assert ast.literal_eval(node) == default, f"{where}: default of {name}"


def test_stub_and_module_have_the_same_public_names():
    stub = set(_top_level(_stub_tree()))
    runtime = {n for n in dir(_core) if _public(n)}
    assert stub - runtime == set(), "in the stub but not in farnav._core"
    assert runtime - stub == set(), "in farnav._core but not in the stub"


def test_stub_functions_have_the_runtime_parameter_names_and_docstrings():
    for name, node in _top_level(_stub_tree()).items():
        if not isinstance(node, ast.FunctionDef):
            continue
        fn = getattr(_core, name)
        assert _params(node) == _runtime_params(fn, drop_self=False), name
        _check_defaults(node, fn, name)
        assert ast.get_docstring(node), f"{name} has no docstring in the stub"
        assert fn.__doc__, f"{name} has no runtime docstring"


def test_stub_classes_have_the_runtime_members_and_signatures():
    for name, node in _top_level(_stub_tree()).items():
        if not isinstance(node, ast.ClassDef):
            continue
        cls = getattr(_core, name)
        assert ast.get_docstring(node), f"class {name} has no docstring in the stub"
        members = {m.name: m for m in node.body if isinstance(m, ast.FunctionDef)}
        runtime_members = {n for n in vars(cls) if _public(n)}
        stub_members = set(members)
        if "__init__" in stub_members:
            stub_members.discard("__init__")
            init = members["__init__"]
            assert _params(init)[1:] == _runtime_params(cls, drop_self=False), f"{name}()"
            _check_defaults(init, cls, f"{name}()")
        else:
            with pytest.raises(TypeError):
                cls()  # results are made by the core only
        assert stub_members == runtime_members - {"__init__"}, name
        for mname in sorted(stub_members):
            m = members[mname]
            attr = inspect.getattr_static(cls, mname)
            is_property = any(isinstance(d, ast.Name) and d.id == "property" for d in m.decorator_list)
            assert is_property == inspect.isgetsetdescriptor(attr), f"{name}.{mname}: property?"
            if not mname.startswith("__"):
                assert ast.get_docstring(m), f"{name}.{mname} has no docstring in the stub"
            if is_property:
                continue
            is_static = any(isinstance(d, ast.Name) and d.id == "staticmethod" for d in m.decorator_list)
            stub_params = _params(m) if is_static else _params(m)[1:]
            assert stub_params == _runtime_params(getattr(cls, mname), drop_self=True), f"{name}.{mname}"
            _check_defaults(m, getattr(cls, mname), f"{name}.{mname}")
