"""The documentation cannot drift from the code.

- ``docs/errors.md`` lists exactly the error lines colporf can print: every ``ColporfError``
  message in ``colporf/`` (read with ``ast``, not imported) and the CLI's own lines for stops and
  bugs, each as a code span, with ``…`` where the message has a value in it.
- ``README.md`` stays short, and every relative link in it and in ``docs/`` points at a file (and,
  with ``#anchor``, at a heading) that exists.

Pure text work: no colporf import, well under a second.
"""

from __future__ import annotations

import ast
import functools
import itertools
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "colporf"
ERRORS_DOC = ROOT / "docs" / "errors.md"
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
README_MAX_LINES = 250

HOLE = "\u2026"  # what a value in a message (an f-string's {...}) is written as in docs/errors.md
ERROR_PREFIX = "colporf: error: "  # how the CLI prints a ColporfError (cli.run_guarded)
LINE_PREFIXES = ("colporf: error", "colporf: internal error", "colporf: interrupted")  # the error lines


# ---------------------------------------------------------------------------------------------
# The messages in the code


def _assignments(func: ast.AST) -> dict[str, list[ast.expr]]:
    """Name -> the values assigned to it anywhere in ``func`` (single-name targets only)."""
    out: dict[str, list[ast.expr]] = {}
    for node in ast.walk(func):
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            out.setdefault(node.targets[0].id, []).append(node.value)
    return out


def _texts(node: ast.expr, scope: dict[str, list[ast.expr]]) -> list[str] | None:
    """Every text ``node`` can evaluate to, values as HOLE; None where it is not a string expression.

    A ``{...}`` whose value is a choice of two non-empty string constants (directly or through a
    name assigned once in the function) gives both texts; any other value is a HOLE."""
    if isinstance(node, ast.Constant):
        return [node.value] if isinstance(node.value, str) else None
    if isinstance(node, ast.JoinedStr):
        parts = []
        for v in node.values:
            if isinstance(v, ast.Constant):
                parts.append([v.value])
            else:
                choices = _choices(v.value, scope)
                parts.append(choices if choices else [HOLE])
        return ["".join(p) for p in itertools.product(*parts)]
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
        left, right = _texts(node.left, scope), _texts(node.right, scope)
        if left is None or right is None:
            return None
        return [a + b for a in left for b in right]
    if isinstance(node, ast.Name) and len(scope.get(node.id, [])) == 1:
        return _texts(scope[node.id][0], scope)
    return None


def _choices(node: ast.expr, scope: dict[str, list[ast.expr]]) -> list[str] | None:
    """The constant alternatives of ``a if c else b`` (both non-empty strings), else None."""
    if isinstance(node, ast.Name) and len(scope.get(node.id, [])) == 1:
        node = scope[node.id][0]
    if isinstance(node, ast.IfExp):
        alternatives = [node.body, node.orelse]
        if all(isinstance(a, ast.Constant) and isinstance(a.value, str) and a.value for a in alternatives):
            return [a.value for a in alternatives]
    return None


def _normal(text: str) -> str:
    """Values side by side read as one: ``(pid ……)`` is ``(pid …)``."""
    return re.sub(f"{HOLE}+", HOLE, text)


def _modules() -> list[tuple[Path, ast.Module]]:
    return [(p, ast.parse(p.read_text(encoding="utf-8"), str(p))) for p in sorted(PACKAGE.rglob("*.py"))]


def _error_classes(modules: list[tuple[Path, ast.Module]]) -> set[str]:
    """ColporfError and every class derived from it, in any module."""
    names, grew = {"ColporfError"}, True
    while grew:
        grew = False
        for _, tree in modules:
            for node in ast.walk(tree):
                if isinstance(node, ast.ClassDef) and node.name not in names and any(
                        (b.id if isinstance(b, ast.Name) else getattr(b, "attr", None)) in names for b in node.bases):
                    names.add(node.name)
                    grew = True
    return names


def _called(node: ast.Call) -> str | None:
    f = node.func
    return f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None


def _calls_with_scope(tree: ast.Module):
    """Every call in ``tree`` with the assignments of its innermost enclosing function."""
    def visit(node: ast.AST, scope: dict[str, list[ast.expr]]):
        for child in ast.iter_child_nodes(node):
            inner = _assignments(child) if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) else scope
            if isinstance(child, ast.Call):
                yield child, inner
            yield from visit(child, inner)
    yield from visit(tree, {})


@functools.cache
def code_lines() -> tuple[dict[str, list[str]], list[str]]:
    """The error lines the code can print -> where (``file:line``), and the sites whose message
    is not a string or f-string literal (so no document could list it)."""
    modules = _modules()
    classes = _error_classes(modules)
    lines: dict[str, list[str]] = {}
    opaque = []
    for path, tree in modules:
        for call, scope in _calls_with_scope(tree):
            name = _called(call)
            where = f"{path.relative_to(ROOT)}:{call.lineno}"
            if name in classes:
                texts = _texts(call.args[0], scope) if call.args else None
                if texts is None:
                    opaque.append(where)
                    continue
                for t in texts:
                    lines.setdefault(_normal(ERROR_PREFIX + t), []).append(where)
            elif name == "echo" and call.args:  # click.echo: the CLI's own lines for stops and bugs
                for t in _texts(call.args[0], scope) or []:
                    if t.startswith(LINE_PREFIXES):
                        lines.setdefault(_normal(t), []).append(where)
    return lines, opaque


# ---------------------------------------------------------------------------------------------
# The messages in the document


FENCE = re.compile(r"^[ \t]*(```|~~~).*?^[ \t]*\1", re.S | re.M)
CODE_SPAN = re.compile(r"(?<!`)(`+)(?!`)(.+?)(?<!`)\1(?!`)", re.S)


def code_spans(markdown: str) -> list[str]:
    """Inline code spans outside fenced blocks, as CommonMark reads them."""
    out = []
    for m in CODE_SPAN.finditer(FENCE.sub("", markdown)):
        text = m.group(2).replace("\n", " ")
        if text.startswith(" ") and text.endswith(" ") and text.strip():
            text = text[1:-1]
        out.append(text)
    return out


def doc_lines() -> set[str]:
    return {_normal(s) for s in code_spans(ERRORS_DOC.read_text(encoding="utf-8")) if s.startswith(LINE_PREFIXES)}


def test_the_code_has_messages_to_check():
    lines, opaque = code_lines()
    assert len(lines) >= 60, f"only {len(lines)} error lines found in {PACKAGE}: has ColporfError moved or been renamed?"
    assert not opaque, ("these ColporfError(...) calls build their message from a variable, so docs/errors.md cannot"
                        f" list it; write it as a string or f-string literal: {', '.join(opaque)}")


def test_every_error_line_is_in_errors_md():
    lines, _ = code_lines()
    documented = doc_lines()
    missing = sorted(f"{line}    ({', '.join(where)})" for line, where in lines.items() if line not in documented)
    assert not missing, (f"{len(missing)} error line(s) the code can print are not in {ERRORS_DOC.relative_to(ROOT)}"
                         " (add each as a code span, values as …):\n" + "\n".join(missing))


def test_errors_md_lists_no_line_the_code_lost():
    lines, _ = code_lines()
    stale = sorted(doc_lines() - set(lines))
    assert not stale, (f"{ERRORS_DOC.relative_to(ROOT)} lists {len(stale)} line(s) the code no longer prints (update"
                       " or remove them):\n" + "\n".join(stale))


# ---------------------------------------------------------------------------------------------
# README length and links


def test_readme_is_short():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines; keep it to {README_MAX_LINES} and move details into docs/"


LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def anchors(markdown: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation but - and _ dropped, spaces as -."""
    seen: dict[str, int] = {}
    out = set()
    for line in FENCE.sub("", markdown).splitlines():
        m = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        slug = re.sub(r"[^\w\- ]", "", m.group(1).lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def test_relative_links_point_at_files():
    broken = []
    for doc in [README, *DOCS]:
        text = doc.read_text(encoding="utf-8")
        prose = CODE_SPAN.sub("", FENCE.sub("", text))
        for target in LINK.findall(prose):
            if re.match(r"[a-z][a-z0-9+.-]*:", target):  # https:, mailto:
                continue
            path, _, anchor = target.partition("#")
            dest = (doc.parent / path).resolve() if path else doc
            where = f"{doc.relative_to(ROOT)}: ({target})"
            if not dest.exists():
                broken.append(f"{where}: no {dest.relative_to(ROOT) if dest.is_relative_to(ROOT) else dest}")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest.read_text(encoding="utf-8")):
                broken.append(f"{where}: no heading #{anchor}")
    assert not broken, "broken links:\n" + "\n".join(broken)
