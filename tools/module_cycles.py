#!/usr/bin/env python3
"""Finds cycles between the modules of the workspace's library crates.

A module's file that names `crate::a::b` or `super::x` depends on that module. Each such
edge is lifted to the two sibling modules under the pair's lowest common ancestor: a use of
`crate::synth::scene` inside `synth::raycast` is the edge raycast -> scene inside `synth`; a
use of `crate::calibrate` inside `stages::average` is stages -> calibrate at the crate's top.
A module using its own parent or child is layering, not a cycle, and is not counted. Test
code (`#[cfg(test)]` to the end of a file) is left out: tests may reach anywhere.

Usage: tools/module_cycles.py [CRATE_SRC_DIR ...]   (default: every library crate)
Exit 1 and one line per cycle when any is found; exit 0 with a summary otherwise.
"""

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CRATES = ["src", "ipc_schemas/src", "ipc/src", "runtime/src", "capi/src"]


def module_of(src: Path, f: Path) -> tuple:
    rel = f.relative_to(src).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] in ("lib", "main", "mod"):
        parts = parts[:-1]
    return tuple(parts)


def strip(text: str) -> str:
    """Drops comments, strings and the test tail of a file."""
    m = re.search(r"^\s*#\[cfg\(test\)\]", text, re.M)
    if m:
        text = text[: m.start()]
    text = re.sub(r"//[^\n]*", "", text)
    text = re.sub(r'"(?:\\.|[^"\\])*"', '""', text)
    return text


def paths_in(text: str):
    """Every `crate::...` and `super::...` path, with grouped imports expanded one level."""
    for m in re.finditer(r"\b(crate|super)((?:::super)*)::(\{[^;]*?\}|[A-Za-z_][\w:]*)", text):
        head, supers, rest = m.group(1), m.group(2), m.group(3)
        ups = (1 if head == "super" else 0) + supers.count("super")
        if rest.startswith("{"):
            depth, cur, items = 0, "", []
            for ch in rest[1:-1]:
                if ch == "{":
                    depth += 1
                elif ch == "}":
                    depth -= 1
                if ch == "," and depth == 0:
                    items.append(cur)
                    cur = ""
                else:
                    cur += ch
            items.append(cur)
            for it in items:
                it = it.strip()
                seg = re.match(r"[A-Za-z_][\w:]*", it)
                if seg:
                    yield head == "crate", ups, seg.group(0).split("::")
        else:
            yield head == "crate", ups, rest.split("::")


def check(src: Path):
    files = sorted(src.rglob("*.rs"))
    modules = {module_of(src, f): f for f in files}
    known = set(modules)
    # Inline modules are not files: a path resolves to its longest prefix that is a file module.
    edges = {}
    for mod, f in modules.items():
        text = strip(f.read_text())
        for from_crate, ups, segs in paths_in(text):
            if from_crate:
                target = ()
            else:
                # `super` in x/a.rs and in x/a/mod.rs (module x::a) is x.
                target = mod[: max(0, len(mod) - ups)]
            path = list(target)
            for s in segs:
                if tuple(path + [s]) in known:
                    path.append(s)
                else:
                    break
            dst = tuple(path)
            # Lift to siblings under the lowest common ancestor.
            i = 0
            while i < min(len(mod), len(dst)) and mod[i] == dst[i]:
                i += 1
            if i == len(mod) or i == len(dst):
                continue  # ancestor or descendant (or itself)
            parent, a, b = mod[:i], mod[i], dst[i]
            edges.setdefault(parent, {}).setdefault(a, {}).setdefault(b, set()).add(
                f"{'::'.join(mod) or 'crate'} -> {'::'.join(dst)}"
            )
    cycles = []
    for parent, graph in edges.items():
        for comp in sccs(graph):
            if len(comp) > 1:
                where = "::".join(parent) or "crate root"
                why = sorted(
                    w for a in comp for b, ws in graph.get(a, {}).items() if b in comp for w in ws
                )
                cycles.append(f"{src.relative_to(ROOT)}: {where}: {' <-> '.join(sorted(comp))} ({'; '.join(why[:6])})")
    return cycles, len(modules)


def sccs(graph):
    """Tarjan's strongly connected components."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]
    nodes = set(graph) | {b for a in graph.values() for b in a}

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            out.append(comp)

    sys.setrecursionlimit(10000)
    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return out


def main():
    crates = sys.argv[1:] or DEFAULT_CRATES
    all_cycles, n = [], 0
    for c in crates:
        src = (ROOT / c).resolve()
        if not src.is_dir():
            print(f"no such crate source folder: {c}", file=sys.stderr)
            sys.exit(2)
        cycles, count = check(src)
        all_cycles += cycles
        n += count
    for c in all_cycles:
        print(c)
    if all_cycles:
        print(f"{len(all_cycles)} module cycle(s) in {n} modules", file=sys.stderr)
        sys.exit(1)
    print(f"no module cycles in {n} modules of {len(crates)} crates")


if __name__ == "__main__":
    main()
