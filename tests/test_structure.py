"""The layout rules of docs/architecture.md: no room too big to read.

A source file holds at most ``MAX_FILE_LINES`` lines of code outside its tests (Rust: the lines
before its first ``#[cfg(test)]``), and a function at most ``MAX_FN_LINES`` lines. A stage that
outgrows them becomes a folder of sub-stages.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MAX_FILE_LINES = 1000
MAX_FN_LINES = 150

_RUST_FN = re.compile(r"^\s*(?:pub(?:\([a-z]+\))?\s+)?(?:const\s+)?(?:unsafe\s+)?fn\s+(\w+)")


def _rust_files() -> list[Path]:
    return sorted(p for p in (ROOT / "crates").glob("*/src/**/*.rs"))


def _python_files() -> list[Path]:
    return sorted((ROOT / "python" / "farnav").rglob("*.py"))


def rust_code_lines(text: str) -> int:
    """Lines before the first ``#[cfg(test)]`` at the start of a line (the module's tests)."""
    n = 0
    for line in text.splitlines():
        if line.startswith("#[cfg(test)]"):
            break
        n += 1
    return n


def _strip_rust_line(line: str) -> str:
    """A line without its string and char literals and its trailing comment, for brace counting."""
    line = re.sub(r'"(?:\\.|[^"\\])*"', '""', line)
    line = re.sub(r"'(?:\\.|[^'\\])'", "''", line)
    return line.split("//", 1)[0]


def rust_functions(text: str) -> list[tuple[str, int, int]]:
    """(name, first line, length in lines) of every function with a body."""
    lines = text.splitlines()
    out = []
    i = 0
    while i < len(lines):
        m = _RUST_FN.match(lines[i])
        if not m:
            i += 1
            continue
        depth, opened, j = 0, False, i
        while j < len(lines):
            s = _strip_rust_line(lines[j])
            if not opened and ";" in s and "{" not in s:
                break  # a declaration without a body (trait item)
            for ch in s:
                if ch == "{":
                    depth += 1
                    opened = True
                elif ch == "}":
                    depth -= 1
            if opened and depth <= 0:
                break
            j += 1
        if opened:
            out.append((m.group(1), i + 1, j - i + 1))
        i += 1
    return out


def python_functions(text: str) -> list[tuple[str, int, int]]:
    tree = ast.parse(text)
    return [(node.name, node.lineno, node.end_lineno - node.lineno + 1)
            for node in ast.walk(tree)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))]


def test_rust_function_finder_measures_bodies():
    src = ("pub fn a(x: u32) -> u32 {\n    let s = \"}\";\n    x\n}\n"
           "trait T { fn b(&self); }\n"
           "fn c() {\n    if true {\n    }\n}\n")
    assert [(n, ln) for n, _, ln in rust_functions(src)] == [("a", 4), ("c", 4)]


def test_no_source_file_over_the_limit():
    big = []
    for p in _rust_files():
        n = rust_code_lines(p.read_text())
        if n > MAX_FILE_LINES:
            big.append(f"{p.relative_to(ROOT)}: {n}")
    for p in _python_files():
        n = len(p.read_text().splitlines())
        if n > MAX_FILE_LINES:
            big.append(f"{p.relative_to(ROOT)}: {n}")
    assert not big, f"files over {MAX_FILE_LINES} lines of code: {big}"


def test_no_function_over_the_limit():
    long = []
    for p in _rust_files():
        text = p.read_text()
        code = "\n".join(text.splitlines()[:rust_code_lines(text)])
        long += [f"{p.relative_to(ROOT)}:{ln} {name} ({n} lines)"
                 for name, ln, n in rust_functions(code) if n > MAX_FN_LINES]
    for p in _python_files():
        long += [f"{p.relative_to(ROOT)}:{ln} {name} ({n} lines)"
                 for name, ln, n in python_functions(p.read_text()) if n > MAX_FN_LINES]
    assert not long, f"functions over {MAX_FN_LINES} lines: {long}"
