"""The native module's type stubs (la3d/_la3d.pyi) name every function and method with
the parameters the native code takes; the package's public names all exist."""

import ast
import inspect
import pathlib

import la3d
from la3d import _la3d


def stub_signatures():
    tree = ast.parse((pathlib.Path(la3d.__file__).parent / "_la3d.pyi").read_text())
    out = {}

    def params(f):
        a = f.args
        names = [p.arg for p in a.posonlyargs + a.args if p.arg != "self"]
        return names + ["*"] * bool(a.kwonlyargs) + [p.arg for p in a.kwonlyargs]

    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            out[node.name] = params(node)
        elif isinstance(node, ast.ClassDef):
            for f in node.body:
                if isinstance(f, ast.FunctionDef) and not any(
                        isinstance(d, ast.Name) and d.id == "property" for d in f.decorator_list):
                    out[f"{node.name}.{f.name}"] = params(f)
    return out


def native_signatures():
    out = {}

    def params(obj):
        sig = inspect.signature(obj)
        names, star = [], False
        for p in sig.parameters.values():
            if p.name in ("self", "$self"):
                continue
            if p.kind == p.KEYWORD_ONLY and not star:
                names.append("*")
                star = True
            names.append(p.name)
        return names

    for name in dir(_la3d):
        obj = getattr(_la3d, name)
        if callable(obj) and not name.startswith("_") and not isinstance(obj, type):
            out[name] = params(obj)
    out["Client.__init__"] = params(_la3d.Client)
    for name, member in vars(_la3d.Client).items():
        if not name.startswith("_") and callable(member):
            out[f"Client.{name}"] = params(getattr(_la3d.Client, name))
    return out


def test_the_stubs_match_the_native_module():
    assert stub_signatures() == native_signatures()


def test_every_public_name_exists():
    for name in la3d.__all__:
        assert hasattr(la3d, name), name
    assert la3d.__version__
