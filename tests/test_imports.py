"""The package's import structure: no cycles, and the runtime never reaches ``cgrs.training``.

The graph is built statically from the source (every ``import``/``from ... import`` anywhere in a
module, function-level ones included; imports under ``if TYPE_CHECKING:`` are left out because they
never run; the module lists given to ``import_backends`` count as imports), so a cycle is found
whichever import happens to run first. A second check imports the library in a fresh interpreter,
runs a search on the demo gallery and looks at ``sys.modules``; a third searches a warm store with the
embedded default (``cgrs search``, ``Retriever.search``, the HTTP API) and finds no torch, transformers or
sentence-transformers loaded.
"""

from __future__ import annotations

import ast
import graphlib
import json
import os
import subprocess
import sys
import textwrap
from collections import defaultdict
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
ROOT = SRC / "cgrs"
# The only module that may import cgrs.training: the `cgrs train` command (training imports the runtime,
# never the reverse).
TRAINING_IMPORTERS = {"cgrs.cli.train"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _is_package(module: str) -> bool:
    return MODULES[module].name == "__init__.py"


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """ids of the nodes under ``if TYPE_CHECKING:`` blocks."""
    skipped: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            test = node.test
            name = test.id if isinstance(test, ast.Name) else test.attr if isinstance(test, ast.Attribute) else None
            if name == "TYPE_CHECKING":
                for child in node.body:
                    skipped.update(id(n) for n in ast.walk(child))
    return skipped


def _resolve(module: str, level: int, target: str | None) -> str:
    """Absolute name of a (possibly relative) import target seen in ``module``."""
    if level == 0:
        return target or ""
    base = module.split(".")
    if not _is_package(module):
        base = base[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


def _owner(name: str) -> str | None:
    """The module of the package that ``name`` (a module or a name inside one) refers to."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def import_edges() -> list[tuple[str, str, str]]:
    """(importer, imported module, "file:line") for every runtime import of a cgrs module by a cgrs module."""
    edges = []
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        skipped = _type_checking_nodes(tree)
        for node in ast.walk(tree):
            if id(node) in skipped:
                continue
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(module, node.level, node.module)
                targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in MODULES else base for alias in node.names]
            elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "import_backends"
                  and len(node.args) == 2 and isinstance(node.args[1], (ast.Tuple, ast.List))):
                targets = [f"{module}.{c.value}" for c in node.args[1].elts if isinstance(c, ast.Constant)]
            for target in targets:
                owner = _owner(target) if target.startswith("cgrs") else None
                if owner and owner != module:
                    edges.append((module, owner, f"{path.relative_to(SRC.parent)}:{node.lineno}"))
    return edges


def _package(module: str) -> str:
    """The package a module belongs to for layering: ``cgrs.x`` (``cgrs.errors`` for a top-level module)."""
    return ".".join(module.split(".")[:2])


def _find_cycle(edges: list[tuple[str, str, str]]) -> str | None:
    """A cycle of the graph as "a -> b (file:line) -> ...", or None."""
    graph: dict[str, set[str]] = defaultdict(set)
    where: dict[tuple[str, str], str] = {}
    for a, b, at in edges:
        graph[a].add(b)
        where.setdefault((a, b), at)
    try:
        # predecessors = what a node imports; a cycle in either direction is the same cycle
        graphlib.TopologicalSorter(graph).prepare()
    except graphlib.CycleError as exc:
        cycle = exc.args[1][::-1]  # graphlib lists it against the edge direction
        return " -> ".join(f"{a} ({where[(a, b)]})" for a, b in zip(cycle, cycle[1:])) + f" -> {cycle[-1]}"
    return None


def test_the_graph_sees_the_imports():
    """Sanity: the graph finds static, function-level and registry-list imports (else the checks below prove nothing)."""
    edges = {(a, b) for a, b, _ in import_edges()}
    assert ("cgrs.pipeline.config", "cgrs.errors") in edges          # from ..errors import DataError
    assert ("cgrs.cli.train", "cgrs.training.lite") in edges         # function-level import
    assert ("cgrs.encoders", "cgrs.encoders.lite") in edges          # import_backends(__name__, ("lite", ...))
    assert len(edges) > 100


def test_no_import_cycle_between_packages():
    edges = [(_package(a), _package(b), at) for a, b, at in import_edges() if _package(a) != _package(b)]
    cycle = _find_cycle(edges)
    assert cycle is None, f"import cycle between packages: {cycle}"


def test_no_import_cycle_between_modules():
    cycle = _find_cycle(import_edges())
    assert cycle is None, f"import cycle between modules: {cycle}"


def test_only_the_train_command_imports_training():
    offenders = [f"{a} imports {b} ({at})" for a, b, at in import_edges()
                 if _package(b) == "cgrs.training" and _package(a) != "cgrs.training" and a not in TRAINING_IMPORTERS]
    assert not offenders, "runtime code imports cgrs.training: " + "; ".join(offenders)


SEARCH_SCRIPT = textwrap.dedent("""
    import json, sys
    import cgrs
    from cgrs.assets import DEMO_GALLERY
    from cgrs.data import open_dataset
    from cgrs.pipeline import Pipeline, PipelineConfig

    pipe = Pipeline(PipelineConfig(cache_dir=sys.argv[1]))
    ds = open_dataset(DEMO_GALLERY, "val")
    g = pipe.build_index(ds.images[:24])   # a part of the gallery: the same code path, less to embed
    (result,) = pipe.search(g, ["boats"])
    print(json.dumps({"hits": len(result.hits), "captioned": sum(h.caption is not None for h in result.hits),
                      "training": sorted(m for m in sys.modules if m.startswith("cgrs.training"))}))
""")


@pytest.mark.slow
def test_import_and_search_load_no_training_module(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    proc = subprocess.run([sys.executable, "-c", SEARCH_SCRIPT, str(tmp_path / "cache")], capture_output=True,
                          text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["hits"] > 0 and report["captioned"] > 0      # both stages ran (captions came from the captioner)
    assert report["training"] == [], f"a search imported training modules: {report['training']}"


WARM_SEARCH_SCRIPT = textwrap.dedent("""
    import json, sys
    from cgrs.cli import main

    cache = sys.argv[1]
    sys.argv = ["cgrs", "search", "boats in a harbour", "-k", "3", "--cache-dir", cache]
    try:
        main()
    except SystemExit as exc:
        assert not exc.code, f"cgrs search exited with {exc.code}"
    from fastapi.testclient import TestClient

    from cgrs import Retriever
    from cgrs.assets import DEMO_GALLERY
    from cgrs.server import create_app

    retriever = Retriever(cache_dir=cache).index(DEMO_GALLERY, split="val")
    hits = retriever.search("a beach next to the sea", k=3)
    with TestClient(create_app(retriever.pipeline, retriever.gallery)) as client:
        status = client.get("/api/search", params={"q": "a beach next to the sea", "k": 3}).status_code
    print(json.dumps({"hits": len(hits), "http": status,
                      "heavy": sorted(m for m in ("torch", "transformers", "sentence_transformers") if m in sys.modules)}))
""")


@pytest.mark.slow
def test_warm_search_imports_no_torch(demo_cache):
    """The embedded default on a warm store (graphs exported, gallery embedded and searched once before):
    ``cgrs search``, ``Retriever.search`` and ``/api/search`` run on ONNX Runtime and numpy alone."""
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    cache = str(demo_cache)
    for command in (["index"], ["search", "a beach next to the sea", "-k", "3"]):   # the store and the graphs warm
        proc = subprocess.run([sys.executable, "-m", "cgrs", *command, "--cache-dir", cache], capture_output=True,
                              text=True, env=env, timeout=900)
        assert proc.returncode == 0, proc.stderr[-3000:]
    proc = subprocess.run([sys.executable, "-c", WARM_SEARCH_SCRIPT, cache], capture_output=True, text=True, env=env,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["hits"] == 3 and report["http"] == 200
    assert report["heavy"] == [], f"a warm search imported {report['heavy']}"


def test_cli_help_imports_no_model_library():
    """`cgrs --help` (and any command's start) pays for no torch, transformers, faiss or matplotlib."""
    script = textwrap.dedent("""
        import sys
        from cgrs.cli import main
        sys.argv = ["cgrs", "--help"]
        try:
            main()
        except SystemExit:
            pass
        heavy = [m for m in ("torch", "transformers", "sentence_transformers", "faiss", "matplotlib") if m in sys.modules]
        print("HEAVY", heavy, file=sys.stderr)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "HEAVY []" in proc.stderr, proc.stderr[-2000:]
