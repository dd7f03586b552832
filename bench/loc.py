"""Lines of code under a source folder, docstrings, comments and blank lines apart.

A line counts when it holds at least one token that is not a comment and not part of a docstring
(the first string statement of a module, class or function). Used for the closing notes of
refactors ("src/ lines before and after").

    python bench/loc.py                       # src/cgrs of this checkout
    python bench/loc.py /tmp/loc-base/src/cgrs src/cgrs --json
"""

from __future__ import annotations

import argparse
import ast
import io
import json
import tokenize
from pathlib import Path

_SKIP = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.ENDMARKER}


def docstring_lines(tree: ast.AST) -> set[int]:
    """Line numbers covered by the docstrings of a parsed module, its classes and functions."""
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                lines.update(range(first.lineno, first.end_lineno + 1))
    return lines


def code_lines(source: str) -> int:
    """Number of lines of ``source`` holding code (not blank, not only a comment, not a docstring)."""
    lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type not in _SKIP:
            lines.update(range(tok.start[0], tok.end[0] + 1))
    return len(lines - docstring_lines(ast.parse(source)))


def count(root: Path) -> dict[str, int]:
    """Code lines per ``.py`` file under ``root`` (paths relative to it), sorted by path."""
    return {str(p.relative_to(root)): code_lines(p.read_text(encoding="utf-8")) for p in sorted(root.rglob("*.py"))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("roots", nargs="*", type=Path, default=[Path(__file__).resolve().parents[1] / "src" / "cgrs"])
    parser.add_argument("--json", action="store_true", help="print per-file counts as JSON")
    parser.add_argument("--files", action="store_true", help="print per-file counts")
    args = parser.parse_args()
    results = {str(root): count(root) for root in args.roots}
    if args.json:
        print(json.dumps({root: {"total": sum(c.values()), "files": c} for root, c in results.items()}, indent=1))
        return
    for root, counts in results.items():
        if args.files:
            for path, n in counts.items():
                print(f"{n:6d}  {path}")
        print(f"{sum(counts.values()):6d}  {root} ({len(counts)} files)")


if __name__ == "__main__":
    main()
