"""The package's imports flow one way (docs/development.md#layout): read with ``ast``, no import."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "colporf"
SHARED = {"colporf", "colporf.geometry", "colporf.profiling", "colporf.config", "colporf.rundir", "colporf.cluster"}
# module prefix -> the colporf modules it may import (beyond its own sub-package)
ALLOWED = {
    "colporf.colmap.": {"colporf", "colporf.geometry", "colporf.profiling"},
    "colporf.features.": SHARED | {"colporf.colmap"},
    "colporf.porf.": SHARED | {"colporf.colmap"},
}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set[str]:
    """The colporf modules ``path`` imports (relative imports resolved; ``TYPE_CHECKING`` blocks left out)."""
    tree = ast.parse(path.read_text())
    package = module_name(path).split(".") if path.name == "__init__.py" else module_name(path).split(".")[:-1]
    skipped = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
               for n in ast.walk(node)}
    out: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
            if base.startswith("colporf"):
                out.add(base)
                for a in node.names:  # ``from .colmap import cameras``: the module itself
                    if (ROOT / f"{base}.{a.name}".replace(".", "/")).with_suffix(".py").is_file():
                        out.add(f"{base}.{a.name}")
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("colporf"))
    return out


def graph() -> dict[str, set[str]]:
    return {module_name(p): imports(p) - {module_name(p)} for p in PACKAGE.rglob("*.py")}


def test_sub_packages_import_only_downwards():
    for module, deps in graph().items():
        for prefix, allowed in ALLOWED.items():
            if module.startswith(prefix):
                own = prefix.rstrip(".")
                bad = {d for d in deps if not (d.startswith(own) or any(d == a or d.startswith(a + ".")
                                                                       for a in allowed - {"colporf"}) or d == "colporf")}
                assert not bad, f"{module} imports {sorted(bad)}"


def test_only_the_cli_imports_the_orchestrator_and_nothing_is_circular():
    g = graph()
    assert {m for m, deps in g.items() if "colporf.refine" in deps} <= {"colporf.cli"}
    assert {m for m, deps in g.items() if "colporf.cli" in deps} <= {"colporf.__main__"}

    done: set[str] = set()

    def visit(m: str, path: tuple[str, ...]) -> None:
        assert m not in path, " -> ".join((*path, m))
        if m in done:
            return
        for d in g.get(m, ()):
            visit(d, (*path, m))
        done.add(m)
    for m in g:
        visit(m, ())
