#!/usr/bin/env python3
"""Largest source files and functions per language (issue: units a reader can hold).

    python3 scripts/unit-sizes.py [--top N] [--rev REV]

Rust functions are measured from the `fn` line to its closing brace (a brace counter that skips
strings, chars and comments well enough for this codebase); Python functions with `ast`. Test
code (files under tests/, `#[cfg(test)]` modules, Python test_*.py) is listed apart. With --rev,
files are read from that git revision instead of the work tree.
"""
import argparse
import ast
import re
import subprocess
import sys


def files(rev):
    out = subprocess.run(["git", "ls-files"] if rev is None else
                         ["git", "ls-tree", "-r", "--name-only", rev],
                         check=True, capture_output=True, text=True).stdout.split()
    return [f for f in out if f.endswith((".rs", ".py"))]


def read(path, rev):
    if rev is None:
        return open(path, encoding="utf-8").read()
    return subprocess.run(["git", "show", f"{rev}:{path}"], check=True,
                          capture_output=True, text=True).stdout


def is_test(path):
    return ("/tests/" in path or path.startswith("tests/") or
            path.rsplit("/", 1)[-1].startswith("test_"))


FN = re.compile(r"^\s*(pub(\([^)]*\))?\s+)?(const\s+)?(async\s+)?(unsafe\s+)?fn\s+(\w+)")


def rust_functions(text):
    """(name, first line, length, in a cfg(test) module) for every fn with a body."""
    lines = text.split("\n")
    test_from = None
    for i, line in enumerate(lines):
        if line.strip() == "#[cfg(test)]":
            test_from = i
            break
    found = []
    for i, line in enumerate(lines):
        m = FN.match(line)
        if not m:
            continue
        depth, started, j = 0, False, i
        while j < len(lines):
            code = re.sub(r'"(\\.|[^"\\])*"', '""', lines[j].split("//")[0])
            code = re.sub(r"'(\\.|[^'\\])'", "''", code)
            if not started and ";" in code and "{" not in code:
                break
            depth += code.count("{") - code.count("}")
            started = started or "{" in code
            if started and depth <= 0:
                found.append((m.group(6), i + 1, j - i + 1,
                              test_from is not None and i > test_from))
                break
            j += 1
    return found


def python_functions(text):
    tree = ast.parse(text)
    return [(n.name, n.lineno, n.end_lineno - n.lineno + 1, False)
            for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--top", type=int, default=5)
    ap.add_argument("--rev")
    args = ap.parse_args()
    for lang, ext, parse in (("Rust", ".rs", rust_functions), ("Python", ".py", python_functions)):
        sizes, fns = [], []
        for f in files(args.rev):
            if not f.endswith(ext):
                continue
            text = read(f, args.rev)
            sizes.append((text.count("\n"), f))
            for name, line, n, in_test_mod in parse(text):
                fns.append((n, f"{f}:{line} {name}", is_test(f) or in_test_mod))
        print(f"== {lang}: largest files (lines)")
        for n, f in sorted(sizes, reverse=True)[:args.top]:
            print(f"  {n:6d}  {f}{'  (test)' if is_test(f) else ''}")
        for label, want_test in (("outside tests", False), ("in tests", True)):
            print(f"== {lang}: longest functions {label} (lines)")
            for n, where, _ in sorted((x for x in fns if x[2] == want_test), reverse=True)[:args.top]:
                print(f"  {n:6d}  {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
