#!/usr/bin/env python3
"""The house's rules, checked over src/: no source file over 800 lines (tests excluded: a
file's `#[cfg(test)] mod tests` block does not count), no function over 120 lines, no
`too_many_arguments` allow, and no import cycle between the crate's top-level modules (a
module's `crate::other` paths outside comments and tests; the binary's `src/cli/` and
`src/main.rs` sit above them all), and no two types documented under one schema name (utoipa
keeps the last of two `ToSchema` types of one name in the OpenAPI document, so answers then
violate it: `#[schema(as = OtherName)]` gives one its own). Prints what breaks them; exits 1
if anything does.

Usage: python3 scripts/house_rules.py [--max-file 800] [--max-fn 120]
"""
import argparse
import os
import re
import sys

FN = re.compile(r"^\s*(pub(\([^)]*\))?\s+)?(const\s+)?(async\s+)?(unsafe\s+)?fn\s+(\w+)")


def code_lines(text):
    """The file's lines before its `#[cfg(test)]` test module."""
    lines = text.split("\n")
    for i, l in enumerate(lines):
        if l.startswith("#[cfg(test)]") and i + 1 < len(lines) and lines[i + 1].startswith("mod tests"):
            return lines[:i]
    return lines


def functions(lines):
    """(name, first line, length) of every fn with a body, by brace matching."""
    out = []
    for i, l in enumerate(lines):
        m = FN.match(l)
        if not m:
            continue
        depth, parens, started = 0, 0, False
        for j in range(i, len(lines)):
            s = re.sub(r'"(\\.|[^"\\])*"', '""', lines[j])
            s = re.sub(r"'(\\.|[^'\\])'", "''", s)
            s = s.split("//")[0]
            parens += s.count("(") + s.count("[") - s.count(")") - s.count("]")
            if not started and parens <= 0 and s.rstrip().endswith(";"):
                break  # a declaration without a body
            depth += s.count("{") - s.count("}")
            if "{" in s:
                started = True
            if started and depth <= 0:
                out.append((m.group(6), i + 1, j - i + 1))
                break
    return out


def module_graph(root):
    """Top-level module -> the top-level modules its code names (`crate::x`)."""
    g = {}
    for d, _, files in os.walk(root):
        for f in files:
            if not f.endswith(".rs"):
                continue
            rel = os.path.relpath(os.path.join(d, f), root)
            top = rel[:-3].split(os.sep)[0]
            if top in ("lib", "main", "cli"):
                continue
            lines = code_lines(open(os.path.join(d, f), encoding="utf-8").read())
            code = "\n".join(l.split("//")[0] for l in lines)
            for m in re.finditer(r"crate::([a-z_]+)", code):
                if m.group(1) != top:
                    g.setdefault(top, set()).add(m.group(1))
    return g


def cycles(g):
    """Every module that reaches itself, with one path that does."""
    found = []
    for s in sorted(g):
        seen, stack = set(), [(s, [s])]
        while stack:
            n, path = stack.pop()
            for m in sorted(g.get(n, ())):
                if m == s:
                    found.append(path + [m])
                    stack = []
                    break
                if m not in seen:
                    seen.add(m)
                    stack.append((m, path + [m]))
    return found


SCHEMA_TYPE = re.compile(r"^\s*pub\s+(struct|enum)\s+(\w+)")
SCHEMA_AS = re.compile(r"schema\(\s*as\s*=\s*([\w:]+)")


def schema_names(root):
    """The schema name of every `ToSchema` type under root (its `schema(as = ...)` if any):
    name -> [file:line, ...]."""
    names = {}
    for d, _, files in os.walk(root):
        for f in sorted(files):
            if not f.endswith(".rs"):
                continue
            p = os.path.join(d, f)
            lines = open(p, encoding="utf-8").read().splitlines()
            for k, l in enumerate(lines):
                if "ToSchema" not in l or "derive" not in l:
                    continue
                alias = None
                for j in range(k, min(k + 12, len(lines))):
                    m = SCHEMA_AS.search(lines[j])
                    if m:
                        alias = m.group(1).split("::")[-1]
                    t = SCHEMA_TYPE.match(lines[j])
                    if t:
                        rel = os.path.relpath(p, os.path.join(root, ".."))
                        names.setdefault(alias or t.group(2), []).append(f"{rel}:{j + 1}")
                        break
    return names


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--max-file", type=int, default=800)
    ap.add_argument("--max-fn", type=int, default=120)
    ap.add_argument("root", nargs="?", default=os.path.join(os.path.dirname(__file__), "..", "src"))
    a = ap.parse_args()
    bad = []
    for d, _, files in os.walk(a.root):
        for f in sorted(files):
            if not f.endswith(".rs"):
                continue
            p = os.path.join(d, f)
            text = open(p, encoding="utf-8").read()
            lines = code_lines(text)
            rel = os.path.relpath(p, os.path.join(a.root, ".."))
            if len(lines) > a.max_file:
                bad.append(f"{rel}: {len(lines)} lines (at most {a.max_file})")
            for name, at, n in functions(lines):
                if n > a.max_fn:
                    bad.append(f"{rel}:{at}: fn {name} is {n} lines (at most {a.max_fn})")
            for k, l in enumerate(lines):
                if "too_many_arguments" in l:
                    bad.append(f"{rel}:{k + 1}: allow(clippy::too_many_arguments)")
    for name, where in schema_names(a.root).items():
        if len(where) > 1:
            bad.append(f"schema name {name} for {len(where)} types: " + ", ".join(where))
    for c in cycles(module_graph(a.root)):
        bad.append("import cycle: " + " -> ".join(c))
    for b in bad:
        print(b)
    print(f"house rules: {len(bad)} broken")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
