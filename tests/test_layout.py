"""The package's house, from the ``ast`` of every module: no import cycles, floors that import
only downwards, no command importing another, no private name used across modules."""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
# where each installed package's files live (pyproject's package-dir)
PACKAGE_DIRS = {"fastsweep": ROOT / "fastsweep", "fastsweep.kernels": ROOT / "kernels",
                "fastsweep.reference": ROOT / "reference"}
COMMANDS = {f"fastsweep.commands.{c}" for c in ("demo", "train", "eval", "predict")}
# the floors, bottom to top; a module may import from its own floor and those below
LIBRARY = ("dtypes", "packed_rig", "checks", "backend", "types", "cameras", "geometry", "kernels", "reference", "ops", "nn",
           "losses", "metrics", "testing", "synthetic")
SHARED = ("checkpoint", "models", "protocol", "data", "classical", "inference", "evaluate", "pictures", "export",
          "train")
TOP = ("commands", "cli", "__main__")


def modules() -> dict:
    """``{dotted name: (path, is_package)}`` of every module of the installed packages."""
    out = {}
    for pkg, folder in PACKAGE_DIRS.items():
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("")
            parts = list(rel.parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            name = ".".join([pkg] + parts)
            if name.startswith("fastsweep.kernels") and pkg == "fastsweep" or \
                    name.startswith("fastsweep.reference") and pkg == "fastsweep":
                continue
            out[name] = (path, is_pkg)
    return out


MODULES = modules()


def _resolve(module: str, is_pkg: bool, level: int, target) -> str:
    if level == 0:
        return target
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


def imports_of(name: str):
    """``[(imported module, imported names or None, line)]`` of module ``name``, every import
    statement anywhere in it (function-level imports count: they are edges too)."""
    path, is_pkg = MODULES[name]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = _resolve(name, is_pkg, node.level, node.module)
            for a in node.names:
                sub = f"{mod}.{a.name}"
                out.append((sub, None, node.lineno) if sub in MODULES else (mod, a.name, node.lineno))
    return [(m, n, line) for m, n, line in out if m == "fastsweep" or m.startswith("fastsweep.")]


def graph() -> dict:
    return {name: {m for m, _, _ in imports_of(name) if m in MODULES and m != name} for name in MODULES}


def floor(name: str):
    parts = name.split(".")
    if len(parts) == 1:
        return None  # the package's own __init__ re-exports lazily
    top = parts[1]
    for i, group in enumerate((LIBRARY, SHARED, TOP)):
        if top in group:
            return i
    raise AssertionError(f"{name}: module in no floor of tests/test_layout.py (add it to one)")


def test_every_module_has_a_floor():
    for name in MODULES:
        floor(name)


def test_no_import_cycles():
    g = graph()
    # a package's __init__ re-exporting its submodules is no cycle: drop edges into a package
    # from its own submodules
    g = {a: {b for b in bs if not (MODULES[b][1] and a.startswith(b + "."))} for a, bs in g.items()}
    index, low, stack, on, sccs = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                sccs.append(sorted(comp))

    for v in g:
        if v not in index:
            visit(v)
    assert not sccs, f"import cycles: {sccs}"


def test_floors_import_downwards_and_commands_stand_alone():
    bad = []
    for name in MODULES:
        f = floor(name)
        for m, _, line in imports_of(name):
            if m not in MODULES or m == "fastsweep":
                continue
            g = floor(m)
            if f is not None and g is not None and g > f:
                bad.append(f"{name}:{line} imports {m} (a higher floor)")
            if name in COMMANDS and m in COMMANDS and m != name:
                bad.append(f"{name}:{line} imports the command {m}")
    assert not bad, "\n".join(bad)


def test_no_private_name_crosses_a_module_line():
    bad = []
    for name in MODULES:
        for m, what, line in imports_of(name):
            leaf = m.rsplit(".", 1)[-1]
            if leaf.startswith("_") and leaf != "__init__" and m != name:
                bad.append(f"{name}:{line} imports the private module {m}")
            if what is not None and what.startswith("_") and not what.startswith("__"):
                bad.append(f"{name}:{line} imports the private name {what} from {m}")
        # attribute access of a private name on an imported fastsweep module (e.g. data._x)
        path, _ = MODULES[name]
        tree = ast.parse(path.read_text())
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                mod = _resolve(name, MODULES[name][1], node.level, node.module)
                for a in node.names:
                    if f"{mod}.{a.name}" in MODULES:
                        aliases[a.asname or a.name] = f"{mod}.{a.name}"
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("fastsweep") and a.asname:
                        aliases[a.asname] = a.name
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases \
                    and node.attr.startswith("_") and not node.attr.startswith("__"):
                bad.append(f"{name}:{node.lineno} uses {aliases[node.value.id]}.{node.attr}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("probe", ["cycle", "upward", "command", "private"])
def test_the_walker_catches_what_it_guards(probe, monkeypatch, tmp_path):
    """The checks above fail on a planted violation (so a passing run means something)."""
    planted = {
        "cycle": ("fastsweep.cameras", "from .geometry import sweep_grid\n"),
        "upward": ("fastsweep.metrics", "from .inference import bind_network\n"),
        "command": ("fastsweep.commands.demo", "from .eval import main\n"),
        "private": ("fastsweep.losses", "from .metrics import _valid\n"),
    }[probe]
    name, line = planted
    path, is_pkg = MODULES[name]
    fake = tmp_path / path.name
    fake.write_text(path.read_text() + "\n" + line)
    monkeypatch.setitem(MODULES, name, (fake, is_pkg))
    check = {"cycle": test_no_import_cycles, "upward": test_floors_import_downwards_and_commands_stand_alone,
             "command": test_floors_import_downwards_and_commands_stand_alone,
             "private": test_no_private_name_crosses_a_module_line}[probe]
    with pytest.raises(AssertionError):
        check()


def test_help_imports_no_torch():
    """``fastsweep --help`` and every command's ``--help`` answer without importing torch."""
    import subprocess
    import sys

    code = ("import sys\nfrom fastsweep.cli import main\n"
            "for argv in (['--help'], ['demo', '--help'], ['train', '--help'], ['eval', '--help'], "
            "['predict', '--help']):\n"
            "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
