"""Benchmarks cannot rot unseen: every script in benchmarks/ has a quick mode that CI runs
(``benchmarks/quick.py``, after the suite in ``.ci/run``), is run by a test here, or is a library
of the scripts that are."""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def load_runner():
    spec = importlib.util.spec_from_file_location("quick", BENCH / "quick.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def has_main(path: Path) -> bool:
    tree = ast.parse(path.read_text())
    return any(isinstance(n, ast.If) and "__main__" in ast.unparse(n.test) for n in tree.body)


def test_every_benchmark_script_has_a_quick_mode_that_something_runs():
    q = load_runner()
    scripts = {p.name for p in BENCH.glob("*.py")}
    listed = set(q.QUICK) | set(q.SUITE) | set(q.LIBRARIES)
    assert scripts == listed, f"not in benchmarks/quick.py: {sorted(scripts - listed)}; gone: {sorted(listed - scripts)}"
    for name in scripts - set(q.LIBRARIES) - {"quick.py"}:
        assert has_main(BENCH / name), name
    for name in set(q.LIBRARIES) - {"quick.py"}:
        assert not has_main(BENCH / name), f"{name} runs on its own: give it a quick mode"
    root = BENCH.parent
    for name, test in q.SUITE.items():
        assert f'"{name}"' in (root / test).read_text() and "--quick" in (root / test).read_text(), (name, test)
    assert "benchmarks/quick.py" in (root / ".ci" / "run").read_text()


def test_a_quick_mode_that_reads_another_ones_output_comes_after_it():
    q = load_runner()
    order = list(q.QUICK)
    for name, first in q.AFTER.items():
        assert order.index(first) < order.index(name), (first, name)  # two at a time: it waits for that one
