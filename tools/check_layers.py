#!/usr/bin/env python3
"""Checks the layer order of ivpost/ against docs/architecture.md (ctest Layers).

The table under the "## Layers" heading of docs/architecture.md lists the
layers bottom first; its "may include" column names the lower layers whose
headers a layer may include (its own always). This script fails on
  - a table entry that points up or sideways (a layer not in an earlier row),
    an unknown layer or a layer listed twice;
  - a folder directly under ivpost/ that is no layer;
  - an `#include "ivpost/<layer>/..."` in ivpost/<x>/ that x's row does not
    allow, an include of "ivpost/<something that is no layer>", and a quoted
    include that climbs out of its folder with "..";
  - an ivpost_layer(<layer> <lower>...) line of ivpost/CMakeLists.txt whose
    links differ from the layer's row, or a layer (other than the top one,
    the executable) without such a line.

Usage: check_layers.py [REPO_ROOT]   (default: the folder above tools/)
Exit status 0 when everything agrees, 1 with one line per problem otherwise.
"""

import pathlib
import re
import sys

SOURCE_SUFFIXES = {".h", ".hh", ".hpp", ".cc", ".cpp", ".cxx", ".inc"}
INCLUDE = re.compile(r'^\s*#\s*include\s*"([^"]+)"', re.MULTILINE)
LAYER_CALL = re.compile(r"^\s*ivpost_layer\(([^)]*)\)", re.MULTILINE)
NAME = re.compile(r"`([a-z_0-9]+)/?`")


def read_table(doc):
    """[(layer, [allowed...])] from the "## Layers" section, bottom row first."""
    text = doc.read_text(encoding="utf-8")
    match = re.search(r"^## Layers\s*$(.*?)(?=^## |\Z)", text, re.MULTILINE | re.DOTALL)
    if not match:
        raise SystemExit(f"{doc}: no '## Layers' section")
    rows = [line.strip() for line in match.group(1).splitlines() if line.strip().startswith("|")]
    if len(rows) < 3:
        raise SystemExit(f"{doc}: the '## Layers' section has no table")
    header = [c.strip().lower() for c in rows[0].strip("|").split("|")]
    try:
        layer_col, include_col = header.index("layer"), header.index("may include")
    except ValueError:
        raise SystemExit(f"{doc}: the layer table needs the columns 'layer' and 'may include', got {header}")
    table = []
    for row in rows[2:]:  # rows[1] is the |---| line
        cells = [c.strip() for c in row.strip("|").split("|")]
        names = NAME.findall(cells[layer_col])
        if len(names) != 1:
            raise SystemExit(f"{doc}: layer cell '{cells[layer_col]}' must name one layer as `name/`")
        table.append((names[0], NAME.findall(cells[include_col])))
    return table


def check_table(table):
    problems, seen = [], []
    for layer, allowed in table:
        if layer in seen:
            problems.append(f"docs/architecture.md: layer {layer} is listed twice")
        for lower in allowed:
            if lower == layer:
                problems.append(f"docs/architecture.md: {layer} lists itself (a layer always includes its own headers)")
            elif lower in seen:
                continue
            elif lower in (name for name, _ in table):
                problems.append(f"docs/architecture.md: {layer} may include {lower}, which is not below it")
            else:
                problems.append(f"docs/architecture.md: {layer} may include {lower}, which is no layer")
        seen.append(layer)
    return problems


def check_tree(root, table):
    problems = []
    layers = {layer: set(allowed) | {layer} for layer, allowed in table}
    src = root / "ivpost"
    for folder in sorted(p for p in src.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if folder.name not in layers:
            problems.append(f"ivpost/{folder.name}/: a folder that is no layer of docs/architecture.md")
    for path in sorted(src.rglob("*")):
        if not path.is_file() or path.suffix not in SOURCE_SUFFIXES:
            continue
        rel = path.relative_to(root)
        parts = path.relative_to(src).parts
        layer = parts[0] if len(parts) > 1 else None  # None: a file at ivpost/ itself (pch.h)
        if layer is not None and layer not in layers:
            continue  # reported above, once per folder
        text = path.read_text(encoding="utf-8", errors="replace")
        for match in INCLUDE.finditer(text):
            target = match.group(1)
            line = text.count("\n", 0, match.start()) + 1
            where = f"{rel}:{line}"
            if ".." in pathlib.PurePosixPath(target).parts:
                problems.append(f'{where}: #include "{target}" climbs out of its folder; write "ivpost/<layer>/..."')
                continue
            if not target.startswith("ivpost/"):
                continue  # a header beside the file
            target_parts = target.split("/")
            to = target_parts[1] if len(target_parts) > 2 else None
            if to not in layers:
                problems.append(f'{where}: #include "{target}" is in no layer')
            elif layer is None:
                problems.append(f'{where}: #include "{target}": files at ivpost/ itself include no layer')
            elif to not in layers[layer]:
                problems.append(f'{where}: #include "{target}": {layer} may not include {to} '
                                f"(docs/architecture.md, Layers)")
    return problems


def check_cmake(root, table):
    problems = []
    cmake = root / "ivpost" / "CMakeLists.txt"
    calls = {}
    for match in LAYER_CALL.finditer(cmake.read_text(encoding="utf-8")):
        words = match.group(1).split()
        if words:
            calls[words[0]] = words[1:]
    allowed = dict(table)
    for layer, links in calls.items():
        if layer not in allowed:
            problems.append(f"ivpost/CMakeLists.txt: ivpost_layer({layer}) is no layer of docs/architecture.md")
        elif sorted(links) != sorted(allowed[layer]):
            problems.append(f"ivpost/CMakeLists.txt: ivpost_layer({layer}) links {' '.join(links) or 'nothing'}, "
                            f"the table allows {' '.join(allowed[layer]) or 'nothing'}")
    for layer, _ in table[:-1]:  # the top layer is the executable
        if layer not in calls:
            problems.append(f"ivpost/CMakeLists.txt: no ivpost_layer({layer} ...) line")
    return problems


def main(argv):
    root = pathlib.Path(argv[1] if len(argv) > 1 else pathlib.Path(__file__).resolve().parent.parent)
    table = read_table(root / "docs" / "architecture.md")
    problems = check_table(table) + check_tree(root, table) + check_cmake(root, table)
    for p in problems:
        print(p)
    if problems:
        print(f"check_layers: {len(problems)} problem(s)")
        return 1
    print(f"check_layers: {len(table)} layers, every include and link agrees with docs/architecture.md")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
