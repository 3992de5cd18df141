"""How far the whole ConfigDict travels: a static walk from `main.run`, baseline and now side by side.

    python experiments/measure_config_walk.py [--base REV]

The walk follows the config object itself (not `config.model` or any other sub-dict): starting at
`largead_jax.main.run` with its parameter `config`, every call that passes a name bound to the whole
config as an argument is followed into the callee, where the parameter that receives it is tracked
in turn. A call that leaves the caller's file is a climb: a reader following the config must open
another file and come back up to go on. Reported, for the working tree and for `--base` (a git
revision, default the commit before the second layout review's first change):
  files     the distinct files whose functions receive the whole config;
  climbs    the distinct (caller, callee) pairs across files that carry it;
  functions the distinct functions that receive it.
Calls the walk cannot resolve statically (methods on instances, callables held in variables) are
counted separately, so that a drop in climbs is not an artefact of unresolved calls.
"""
from __future__ import annotations

import argparse
import ast
import subprocess
import sys
import tarfile
import tempfile
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

PACKAGE = "largead_jax"
DEFAULT_BASE = "2f59302"  # the parent of 262b1d8, the first commit of the second layout review


@dataclass
class Module:
    name: str
    path: str
    tree: ast.Module
    functions: dict = field(default_factory=dict)   # qualname -> FunctionDef ("f" or "Class.f")
    classes: set = field(default_factory=set)
    imports: dict = field(default_factory=dict)     # local alias -> (module, attribute or None)
    tables: dict = field(default_factory=dict)      # module-level dict name -> its value nodes (dispatch tables)


def _module_name(rel: Path) -> str:
    parts = list(rel.with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve_relative(module: str, is_package: bool, level: int, target: str | None) -> str:
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    if level > 1:
        base = base[:-(level - 1)]
    return ".".join(base + ([target] if target else []))


def load_package(root: Path) -> dict[str, Module]:
    modules = {}
    for path in sorted((root / PACKAGE).rglob("*.py")):
        rel = path.relative_to(root)
        name = _module_name(rel)
        tree = ast.parse(path.read_text(), filename=str(rel))
        mod = Module(name, str(rel), tree)
        is_package = path.name == "__init__.py"
        for node in tree.body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                mod.functions[node.name] = node
            elif isinstance(node, ast.ClassDef):
                mod.classes.add(node.name)
                for item in node.body:
                    if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef)):
                        mod.functions[f"{node.name}.{item.name}"] = item
            elif (isinstance(node, ast.Assign) and isinstance(node.value, ast.Dict)
                  and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name)):
                mod.tables[node.targets[0].id] = node.value.values
        for node in ast.walk(tree):  # imports inside functions count too
            if isinstance(node, ast.ImportFrom):
                src = (_resolve_relative(name, is_package, node.level, node.module)
                       if node.level else node.module or "")
                for a in node.names:
                    mod.imports[a.asname or a.name] = (src, a.name)
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.asname:
                        mod.imports[a.asname] = (a.name, None)
        modules[name] = mod
    return modules


def resolve(modules, module: str, attr: str, depth: int = 0):
    """(module, qualname) of `attr` as seen from `module`, following re-exports; None if unknown."""
    mod = modules.get(module)
    if mod is None or depth > 8:
        return None
    if attr in mod.functions:
        return module, attr
    if attr in mod.classes:
        return (module, f"{attr}.__init__") if f"{attr}.__init__" in mod.functions else (module, attr)
    if attr in mod.imports:
        src, name = mod.imports[attr]
        if name is None:
            return None
        if f"{src}.{name}" in modules:
            return None  # a module, not a callable
        return resolve(modules, src, name, depth + 1)
    return None


def _callee(modules, mod: Module, func: ast.expr, cls: str | None):
    if isinstance(func, ast.Name):
        return resolve(modules, mod.name, func.id)
    if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name):
        owner = func.value.id
        if owner in ("cls", "self") and cls is not None:
            q = f"{cls}.{func.attr}"
            return (mod.name, q) if q in mod.functions else None
        if owner in mod.classes:
            q = f"{owner}.{func.attr}"
            return (mod.name, q) if q in mod.functions else None
        if owner in mod.imports:
            src, name = mod.imports[owner]
            target = src if name is None else f"{src}.{name}"
            if target in modules:  # module.attr
                return resolve(modules, target, func.attr)
            r = resolve(modules, src, name) if name else None
            if r and (r[1].endswith(".__init__") or r[1] in modules[r[0]].classes):  # Class.method, imported
                q = f"{r[1].split('.')[0]}.{func.attr}"
                return (r[0], q) if q in modules[r[0]].functions else None
    return None


def _table_entries(modules, mod: Module, fn, name: str) -> list:
    """The callables a local `name` may hold when it was unpacked from a dispatch table
    (`job, picture = JOBS[key]`): each entry's element, a function or a lambda (registered as
    `TABLE[i]`, a pseudo-function of the module)."""
    out = []
    for node in ast.walk(fn):
        if not (isinstance(node, ast.Assign) and isinstance(node.value, ast.Subscript)
                and isinstance(node.value.value, ast.Name)):
            continue
        table, home = node.value.value.id, mod
        if table not in home.tables and table in mod.imports:   # a table imported from its module
            src, attr = mod.imports[table]
            home, table = modules.get(src), attr
        if home is None or table not in home.tables:
            continue
        for target in node.targets:
            slots = [target] if isinstance(target, ast.Name) else getattr(target, "elts", [])
            for pos, slot in enumerate(slots):
                if not (isinstance(slot, ast.Name) and slot.id == name):
                    continue
                for i, entry in enumerate(home.tables[table]):
                    value = entry.elts[pos] if isinstance(target, ast.Tuple) and isinstance(entry, ast.Tuple) else entry
                    if isinstance(value, ast.Lambda):
                        q = f"{table}[{i}].{pos}"
                        home.functions[q] = value
                        out.append((home.name, q))
                    elif isinstance(value, ast.Name):
                        r = resolve(modules, home.name, value.id)
                        if r is not None:
                            out.append(r)
    return out


def _params(fn) -> list[str]:
    a = fn.args
    return [p.arg for p in a.posonlyargs + a.args]


def walk(modules, start=(f"{PACKAGE}.main", "run"), param="config"):
    seen = {}            # (module, qualname) -> tracked parameter names
    climbs, unresolved = set(), 0
    todo = [(start, {param})]
    while todo:
        key, names = todo.pop()
        if names <= seen.get(key, set()):
            continue
        seen[key] = seen.get(key, set()) | names
        mod = modules[key[0]]
        fn = mod.functions[key[1]]
        cls = key[1].split(".")[0] if "." in key[1] else None
        for node in ast.walk(fn):
            if not isinstance(node, ast.Call):
                continue
            passed = [(i, None) for i, a in enumerate(node.args) if isinstance(a, ast.Name) and a.id in names]
            passed += [(None, k.arg) for k in node.keywords if isinstance(k.value, ast.Name) and k.value.id in names]
            if not passed:
                continue
            target = _callee(modules, mod, node.func, cls)
            if target is None and isinstance(node.func, ast.Name):
                entries = _table_entries(modules, mod, fn, node.func.id)
            else:
                entries = [target] if target is not None else []
            entries = [t for t in entries if t[1] in modules[t[0]].functions]
            if not entries:
                unresolved += 1
            for target in entries:
                _follow(modules, mod, key, target, passed, climbs, todo)
    files = {modules[m].path for m, _ in seen}
    return {"files": len(files), "climbs": len(climbs), "functions": len(seen), "unresolved calls": unresolved,
            "_files": sorted(files), "_climbs": sorted(climbs)}


def _follow(modules, mod, key, target, passed, climbs, todo):
    params = _params(modules[target[0]].functions[target[1]])
    offset = 1 if "." in target[1] and params[:1] and params[0] in ("self", "cls") else 0
    got = set()
    for i, kw in passed:
        if kw is not None:
            got.add(kw)
        elif i + offset < len(params):
            got.add(params[i + offset])
    if not got:
        return
    if modules[target[0]].path != mod.path:
        climbs.add((key, target))
    todo.append((target, got))


def tree_at(rev: str, into: Path) -> Path:
    data = subprocess.run(["git", "archive", rev, PACKAGE], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(data)) as t:
        t.extractall(into, filter="data")
    return into


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", default=DEFAULT_BASE, help="git revision to compare with")
    p.add_argument("--list", action="store_true", help="list the climbs of the working tree")
    args = p.parse_args(argv)
    repo = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        base = walk(load_package(tree_at(args.base, Path(tmp))))
    now = walk(load_package(repo))
    print(f"{'':18s}{'base ' + args.base:>16s}{'working tree':>16s}")
    for k in ("files", "climbs", "functions", "unresolved calls"):
        print(f"{k:18s}{base[k]:>16d}{now[k]:>16d}")
    print(f"climbs now / base: {now['climbs'] / max(base['climbs'], 1):.2f}")
    if args.list:
        for (a, b) in now["_climbs"]:
            print(f"  {a[0]}.{a[1]} -> {b[0]}.{b[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
