"""The layout rules of docs/architecture.md, checked on the imports (ast) of every module.

Every import statement counts, also the ones inside functions (a lazy import is still a
dependency). Module names are dotted paths from the repository root.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("io", "tracking", "diagnosis", "sinks", "apps", "cli")

#: modules still above the size rule, with the issue that splits them; an entry may only
#: shrink, and goes when its module is split (docs/architecture.md, "Size")
KNOWN_LARGE = {
}
MAX_LINES = 850  # "about 800" (issue 11): a module a newcomer reads in one sitting


def _modules():
    out = {}
    files = [ROOT / "spiralwatch_errors.py", *sorted((ROOT / "model").rglob("*.py")),
             *sorted((ROOT / "monitor").rglob("*.py"))]
    for f in files:
        rel = f.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        out[".".join(parts)] = (f, is_pkg)
    return out


MODULES = _modules()


def _imports(name: str) -> set[str]:
    """Every module ``name`` imports (resolved to a module of this repository where possible)."""
    path, is_pkg = MODULES[name]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if is_pkg else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in MODULES else mod for a in node.names]
        else:
            continue
        for t in targets:
            # the longest prefix that is a module of ours (a name imported from it counts as it)
            parts = t.split(".")
            while parts and ".".join(parts) not in MODULES:
                parts.pop()
            found.add(".".join(parts) if parts else t)
    found.discard(name)
    return found


GRAPH = {m: _imports(m) for m in MODULES}


def _part(mod: str) -> str:
    p = mod.split(".")
    if p[0] == "monitor" and len(p) > 1 and p[1] in PARTS:
        return p[1]
    return p[0]


def _violations(src_prefix, forbidden):
    bad = []
    for m, deps in GRAPH.items():
        if m == src_prefix or m.startswith(src_prefix + "."):
            for d in deps:
                if any(d == f or d.startswith(f + ".") for f in forbidden):
                    bad.append(f"{m} imports {d}")
    return sorted(bad)


def test_every_module_is_seen():
    # the check is only as good as its coverage: the tree has all six parts and the model
    assert {_part(m) for m in MODULES} >= {"model", "spiralwatch_errors", *PARTS}
    assert len(MODULES) > 40


@pytest.mark.parametrize(("part", "forbidden"), [
    ("spiralwatch_errors", ("model", "monitor")),
    ("model", ("monitor",)),
    ("monitor.io", ("model", *(f"monitor.{p}" for p in PARTS if p != "io"))),
    ("monitor.tracking", ("model", "monitor.diagnosis", "monitor.sinks", "monitor.apps", "monitor.cli")),
    ("monitor.diagnosis", ("monitor.sinks", "monitor.apps", "monitor.cli")),
    ("monitor.sinks", ("monitor.diagnosis", "monitor.apps", "monitor.cli")),
    ("monitor.apps", ("monitor.cli",)),
])
def test_dependencies_point_one_way(part, forbidden):
    assert _violations(part, forbidden) == []


def test_no_import_cycles():
    # Tarjan's strongly connected components over the module graph (imports of ours only)
    index, low, stack, on, sccs = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in GRAPH[v]:
            if w not in GRAPH:
                continue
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

    for v in GRAPH:
        if v not in index:
            visit(v)
    assert sccs == []


def test_the_cycle_check_finds_a_cycle(monkeypatch):
    # the check above can fail: a two-module cycle planted in the graph is found
    planted = {"a": {"b"}, "b": {"a"}}
    monkeypatch.setattr(__import__(__name__), "GRAPH", planted)
    with pytest.raises(AssertionError):
        test_no_import_cycles()


def test_module_size():
    too_big = {}
    for m, (path, _) in MODULES.items():
        if _part(m) == "cli":
            continue
        n = path.read_text(encoding="utf-8").count("\n")
        if m in KNOWN_LARGE:
            assert n <= KNOWN_LARGE[m][0], f"{m} grew to {n} lines; it is to be split ({KNOWN_LARGE[m][1]})"
        elif n > MAX_LINES:
            too_big[m] = n
    assert too_big == {}
    # an entry whose module was split must go
    assert [m for m in KNOWN_LARGE if m in MODULES and
            MODULES[m][0].read_text(encoding="utf-8").count("\n") <= MAX_LINES] == []


def test_core_imports_without_adapters():
    # the numerical core needs only the runtime numerics: no rerun, matplotlib, asyncio servers or CLI
    adapters = ("rerun", "matplotlib", "argparse", "asyncua", "aiohttp")
    bad = []
    for m, deps in GRAPH.items():
        if _part(m) in ("model", "tracking", "diagnosis", "io") and not m.startswith("model.plots"):
            bad += [f"{m} imports {d}" for d in deps if d.split(".")[0] in adapters]
    assert bad == []


#: the names a stage of monitor/tracking/ may give the tracker or its context (TrackerContext)
TRACKER_NAMES = ("tr", "tracker", "ctx", "context")


def _tracker_coupling(source: str) -> list[str]:
    """What in a stage module reaches into the tracker: a private attribute (``_name``) of a
    tracker or context it holds (``tr._x``, ``self.tr._x``, ``ctx._tr``, ``self.ctx._x``), and
    any reference to the tracker object itself (a parameter or attribute ``tr``/``tracker``):
    a stage is given the tracker's context and the stages it uses, not the tracker."""
    bad = []

    def holder(v):  # tr, ctx, self.tr, self.ctx, ...
        return (isinstance(v, ast.Name) and v.id in TRACKER_NAMES) or (
            isinstance(v, ast.Attribute) and v.attr in TRACKER_NAMES and isinstance(v.value, ast.Name)
            and v.value.id == "self")

    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__") \
                and holder(node.value):
            bad.append(f"line {node.lineno}: {ast.unparse(node)}")
        elif isinstance(node, ast.arg) and node.arg in ("tr", "tracker"):
            bad.append(f"line {node.lineno}: parameter {node.arg}")
        elif isinstance(node, ast.Attribute) and node.attr in ("tr", "tracker") and isinstance(node.value, ast.Name) \
                and node.value.id == "self":
            bad.append(f"line {node.lineno}: {ast.unparse(node)}")
    return bad


def test_tracking_stages_use_the_tracker_context_not_the_tracker():
    # docs/tracker.md, "The stages": only tracker.py touches the tracker's fields
    bad = {}
    for m, (path, _) in MODULES.items():
        if m.startswith("monitor.tracking.") and m != "monitor.tracking.tracker":
            found = _tracker_coupling(path.read_text(encoding="utf-8"))
            if found:
                bad[m] = found
    assert bad == {}


def test_the_tracker_coupling_check_finds_coupling():
    # the check above can fail: each way back to the god object is found, the interface is not
    assert len(_tracker_coupling("def f(tr):\n    return tr._counts\n")) == 2
    assert _tracker_coupling("class G:\n    def f(self):\n        self.tr._outl[0] += 1\n") != []
    assert _tracker_coupling("def f(self):\n    return self.ctx._tr\n") == ["line 2: self.ctx._tr"]
    assert _tracker_coupling("def f(self, ctx):\n    ctx.count('steps')\n    return self.filt.ekf.x\n") == []
