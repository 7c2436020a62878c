#!/usr/bin/env python3
"""Size and include-graph figures of the C++ tree (issue 18's before/after numbers).

    python3 tools/code_stats.py [SRC_DIR] [--depth 1] [--columns 100] [--top 10]

SRC_DIR is the ivpost/ source folder (default: this checkout's ivpost/). It prints:
  * files and lines (.h, .cc, .cpp, .hpp), the largest file, files over 1000 and over 500 lines;
  * folder-level include edges: folder A -> folder B when a file in A includes a header in B
    (`#include "ivpost/B/..."`, or a quoted path relative to the including file), with the
    number of include lines; --depth 2 splits folders one level further (envs/fetch);
  * include cycles between folders: each strongly connected component of that graph with more
    than one folder, and each pair of folders that include each other, with an example include;
  * lines over --columns columns (tabs count as one column, as clang-format's ColumnLimit).
"""
import argparse
import collections
import os
import re
import sys

EXTS = (".h", ".hpp", ".cc", ".cpp")
INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"')


def folder_of(rel, depth):
    """rel: a path relative to SRC_DIR. Files directly in SRC_DIR belong to '.'."""
    parts = rel.split("/")[:-1]
    return "/".join(parts[:depth]) if parts else "."


def tarjan(nodes, edges):
    index, low, on, stack, out = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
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
            out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return out


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("src", nargs="?", default=os.path.join(here, "..", "ivpost"))
    ap.add_argument("--depth", type=int, default=1, help="folder depth of the include graph")
    ap.add_argument("--columns", type=int, default=100)
    ap.add_argument("--top", type=int, default=10, help="how many of the largest files to list")
    args = ap.parse_args()
    src = os.path.abspath(args.src)
    prefix = os.path.basename(src)  # "ivpost": includes are written "ivpost/<folder>/..."

    files = []
    for d, dirs, names in os.walk(src):
        dirs.sort()
        for n in sorted(names):
            if n.endswith(EXTS):
                files.append(os.path.relpath(os.path.join(d, n), src).replace(os.sep, "/"))
    sizes, long_lines, long_by_file = {}, 0, collections.Counter()
    edges = collections.defaultdict(collections.Counter)  # folder -> folder -> include lines
    example = {}
    unresolved = 0
    for rel in files:
        with open(os.path.join(src, rel), encoding="utf-8", errors="replace") as f:
            lines = f.read().split("\n")
        if lines and lines[-1] == "":
            lines.pop()
        sizes[rel] = len(lines)
        a = folder_of(rel, args.depth)
        for line in lines:
            if len(line) > args.columns:
                long_lines += 1
                long_by_file[rel] += 1
            m = INCLUDE.match(line)
            if not m:
                continue
            inc = m.group(1)
            if inc.startswith(prefix + "/"):
                target = inc[len(prefix) + 1:]
            else:
                target = os.path.normpath(os.path.join(os.path.dirname(rel), inc))
                target = target.replace(os.sep, "/")
            if not os.path.exists(os.path.join(src, target)):
                unresolved += 1  # a third-party or generated header
                continue
            b = folder_of(target, args.depth)
            if a != b:
                edges[a][b] += 1
                example.setdefault((a, b), f"{rel} includes {inc}")

    total = sum(sizes.values())
    by_ext = collections.Counter()
    for rel, n in sizes.items():
        by_ext[os.path.splitext(rel)[1]] += 1
    print(f"== {src}")
    print(f"files: {len(files)} ({', '.join(f'{k} {v}' for k, v in sorted(by_ext.items()))}), "
          f"lines: {total}")
    ranked = sorted(sizes.items(), key=lambda kv: (-kv[1], kv[0]))
    if ranked:
        print(f"largest file: {ranked[0][0]} ({ranked[0][1]} lines)")
    print(f"largest {args.top}: " + ", ".join(f"{r} {n}" for r, n in ranked[:args.top]))
    for limit in (1000, 500):
        over = [(r, n) for r, n in ranked if n > limit]
        print(f"files over {limit} lines: {len(over)}" +
              (": " + ", ".join(f"{r} {n}" for r, n in over) if over else ""))

    folders = sorted({folder_of(r, args.depth) for r in files})
    print(f"\nfolders (depth {args.depth}): {len(folders)}")
    for a in folders:
        n = sum(1 for r in files if folder_of(r, args.depth) == a)
        ln = sum(sizes[r] for r in files if folder_of(r, args.depth) == a)
        print(f"  {a}: {n} files, {ln} lines")
    n_edges = sum(len(v) for v in edges.values())
    print(f"\nfolder include edges: {n_edges} (A -> B: include lines)"
          + (f"; {unresolved} includes outside {prefix}/ ignored" if unresolved else ""))
    for a in sorted(edges):
        print(f"  {a} -> " + ", ".join(f"{b} ({c})" for b, c in sorted(edges[a].items())))

    comps = [c for c in tarjan(folders, {a: set(v) for a, v in edges.items()}) if len(c) > 1]
    print(f"\ninclude cycles between folders: {len(comps)} strongly connected group(s)")
    for c in comps:
        print("  {" + ", ".join(c) + "}")
    pairs = sorted((a, b) for a in edges for b in edges[a] if a < b and a in edges.get(b, {}))
    print(f"mutual includes (A <-> B): {len(pairs)}")
    for a, b in pairs:
        print(f"  {a} <-> {b}: {example[(a, b)]}; {example[(b, a)]}")

    print(f"\nlines over {args.columns} columns: {long_lines} in {len(long_by_file)} files")
    worst = long_by_file.most_common(5)
    if worst:
        print("  most: " + ", ".join(f"{r} {n}" for r, n in worst))
    return 0


if __name__ == "__main__":
    sys.exit(main())
