#!/usr/bin/env python3
"""Fails when README.md, docs/*.md or results/**/*.md cite a repository path that does not exist.

    /usr/bin/python3 tools/check_doc_paths.py [--root DIR] [-v]

What counts as a cited path:
  * the target of a Markdown link or image, [text](target) (not http(s):, mailto:
    or a bare #anchor), resolved against the Markdown file's folder;
  * a word inside `inline code`, or on a command line of a fenced code block (one
    that starts with ivpost, build/bin/, tools/, python3, ... or continues one
    with a trailing backslash; YAML, C++ and printed output are examples), that
    contains a '/' and whose first folder is a top-level entry of the repository
    (ivpost/, docs/, results/, ...), resolved against the repository root; a
    first folder that is one of ivpost/'s subfolders (`flows/maf.h`) is
    resolved against ivpost/. The word after --out, -o or --out-dir is an output
    and is not checked;
  * in a run's Markdown under results/ (not a README.md), a file name that is a
    whole `inline code` span (`metrics.csv`), resolved against its folder.
Paths of other repositories (gym `fetch_env.py`, Kitchen2D `kitchen2d/pour.py`)
do not start with one of this repository's top-level entries and are not checked.

Placeholders: a path is checked up to its first part that holds <...>, "..." or
"$" (`results/task_selection/certificates/<subset>/` checks the folder
`results/task_selection/certificates/`); {a,b} is expanded and each expansion
must exist; * and ? must match at least one file. A trailing ":LINE" is dropped.
A path without its extension (`ivpost/rollout/fetch_rollout` for .h and .cc)
exists when some PATH.EXT does. OUTPUTS below lists the paths that the docs
name on purpose although they do not exist (what a command writes).

A path exists when git tracks it (or tracks something under it); outside a git
checkout, when it is on disk. Prints the number of paths checked and each
missing one as FILE:LINE: PATH; exits 1 when any is missing.
"""
import argparse
import glob
import os
import re
import subprocess
import sys

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
CODE = re.compile(r"`([^`\n]+)`")
FENCE = re.compile(r"^\s*(```|~~~)")
# Characters that end a path inside a command line or a sentence.
STRIP = "\"'()[],;:.!?"
PLACEHOLDER = re.compile(r"<[^>]*>|\.\.\.|\$|%")
COMMANDS = {"ivpost", "python3", "/usr/bin/python3", "cmake", "ctest", "bash", "sh", "tensorboard",
            "git", "$"}
COMMAND_PREFIXES = ("build/", "tools/", "./build/", "./tools/")
OUTPUT_FLAGS = ("--out", "-o", "--out-dir")
# Paths that the docs cite although they do not exist, on purpose: what a command writes.
OUTPUTS = {
    # docs/policies.md: the converted checkpoint that her_to_torchscript.py writes
    "policies/push_td.pt",
}


def tracked_paths(root):
    """The set of tracked files and of every folder above them, or None outside git."""
    try:
        out = subprocess.run(["git", "-C", root, "ls-files", "-z"], check=True,
                             capture_output=True).stdout.decode()
    except (OSError, subprocess.CalledProcessError):
        return None
    files = [f for f in out.split("\0") if f]
    if not files:
        return None
    have = set()
    for f in files:
        if not os.path.lexists(os.path.join(root, f)):
            continue  # removed in the working tree, not yet committed
        have.add(f)
        parts = f.split("/")
        for i in range(1, len(parts)):
            have.add("/".join(parts[:i]))
    return have


def ignored_paths(root, paths):
    """The subset of paths that git ignores (empty outside git)."""
    if not paths:
        return set()
    try:
        out = subprocess.run(["git", "-C", root, "check-ignore", "-z", "--stdin"],
                             input="\0".join(paths).encode(), capture_output=True).stdout.decode()
    except OSError:
        return set()
    return {f for f in out.split("\0") if f}


def expand_braces(path):
    m = re.search(r"\{([^{}]*)\}", path)
    if not m:
        return [path]
    out = []
    for alt in m.group(1).split(","):
        out.extend(expand_braces(path[:m.start()] + alt + path[m.end():]))
    return out


class Checker:
    def __init__(self, root):
        self.root = os.path.abspath(root)
        self.tracked = tracked_paths(self.root)
        if self.tracked is not None:
            self.top = {p for p in self.tracked if "/" not in p}
        else:
            self.top = set(os.listdir(self.root))
        self.top -= {".git"}
        ivpost = os.path.join(self.root, "ivpost")
        self.ivpost_sub = set()
        if os.path.isdir(ivpost):
            self.ivpost_sub = {d for d in os.listdir(ivpost)
                               if os.path.isdir(os.path.join(ivpost, d))}
        self.checked = 0
        self.missing = []

    def exists(self, rel):
        """rel: a normalised path relative to the root, maybe with * or ?."""
        rel = rel.rstrip("/")
        if rel in ("", "."):
            return True
        if rel.startswith("../"):
            return False
        if any(c in rel for c in "*?["):
            if self.tracked is not None:
                import fnmatch
                return any(fnmatch.fnmatchcase(p, rel) for p in self.tracked)
            return bool(glob.glob(os.path.join(self.root, rel)))
        if self.tracked is not None:
            if rel in self.tracked:
                return True
            return "." not in os.path.basename(rel) and any(
                p.startswith(rel + ".") and "/" not in p[len(rel):] for p in self.tracked)
        if os.path.exists(os.path.join(self.root, rel)):
            return True
        stem = os.path.join(self.root, rel)
        return "." not in os.path.basename(rel) and bool(glob.glob(stem + ".*"))

    def check(self, md, lineno, path, base):
        """path as cited; base: the folder (relative to the root) it is resolved against."""
        path = path.split("#")[0]
        path = re.sub(r":\d+(-\d+)?$", "", path)
        if not path:
            return
        parts = path.split("/")
        for i, p in enumerate(parts):
            if PLACEHOLDER.search(p):
                parts = parts[:i]
                break
        if not parts or parts == [""]:
            return
        path = "/".join(parts)
        if path in OUTPUTS:
            return
        self.checked += 1
        for one in expand_braces(path):
            rel = os.path.normpath(os.path.join(base, one)).replace(os.sep, "/")
            if not self.exists(rel):
                self.missing.append(f"{md}:{lineno}: {path}")
                return

    def code_word(self, md, lineno, word, md_dir, whole_span):
        word = word.strip(STRIP)
        if word.startswith("--") and "=" in word:
            word = word.split("=", 1)[1]
        word = word.strip(STRIP)
        if not word or "://" in word:
            return
        if word.startswith("./"):
            word = word[2:]
        first = word.split("/")[0]
        if "/" in word and first in self.top:
            self.check(md, lineno, word, "")
        elif "/" in word and first in self.ivpost_sub and first not in self.top:
            self.check(md, lineno, word, "ivpost")
        elif (whole_span and md.startswith("results/") and os.path.basename(md) != "README.md"
              and "/" not in word
              and re.fullmatch(r"[\w.*-]+\.[A-Za-z0-9]+", word)):
            self.check(md, lineno, word, md_dir)

    def scan(self, md):
        md_dir = os.path.dirname(md)
        with open(os.path.join(self.root, md), encoding="utf-8") as f:
            lines = f.read().split("\n")
        in_fence = False
        continued = False
        for lineno, line in enumerate(lines, 1):
            if FENCE.match(line):
                in_fence = not in_fence
                continue
            if in_fence:
                stripped = line.strip()
                first = stripped.split()[0] if stripped else ""
                is_command = first in COMMANDS or (first.startswith(COMMAND_PREFIXES)
                                                   and not first.endswith(":"))
                if is_command or continued:
                    self.command(md, lineno, stripped.split(), md_dir)
                continued = stripped.endswith("\\")
                continue
            for m in LINK.finditer(line):
                target = m.group(1)
                if re.match(r"[a-z]+:", target) or target.startswith("#"):
                    continue
                self.check(md, lineno, target, md_dir)
            for m in CODE.finditer(line):
                words = m.group(1).split()
                if len(words) == 1:
                    self.code_word(md, lineno, words[0], md_dir, whole_span=True)
                else:
                    self.command(md, lineno, words, md_dir)

    def command(self, md, lineno, words, md_dir):
        skip = False
        for word in words:
            if word.startswith("#"):
                break  # a shell comment
            if skip:
                skip = False
                continue
            if word in OUTPUT_FLAGS:
                skip = True
                continue
            if word.split("=", 1)[0] in OUTPUT_FLAGS:
                continue
            self.code_word(md, lineno, word, md_dir, whole_span=False)

    def files(self):
        out = []
        if os.path.exists(os.path.join(self.root, "README.md")):
            out.append("README.md")
        docs = glob.glob(os.path.join(self.root, "docs", "*.md"))
        out += sorted(os.path.relpath(p, self.root) for p in docs)
        runs = glob.glob(os.path.join(self.root, "results", "**", "*.md"), recursive=True)
        runs = sorted(os.path.relpath(p, self.root).replace(os.sep, "/") for p in runs)
        # Not the Markdown in folders git ignores (a grid's cell runs under
        # results/estimators/ablation.csv.runs/ while it is running).
        ignored = ignored_paths(self.root, runs)
        out += [p for p in runs if p not in ignored]
        return [p.replace(os.sep, "/") for p in out]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--root", default=os.path.join(here, ".."))
    ap.add_argument("-v", "--verbose", action="store_true", help="list the Markdown files read")
    args = ap.parse_args()
    c = Checker(args.root)
    files = c.files()
    for md in files:
        if args.verbose:
            print("reading", md)
        c.scan(md)
    for m in c.missing:
        print(m)
    print(f"check_doc_paths: {c.checked} cited paths in {len(files)} Markdown files, "
          f"{len(c.missing)} missing")
    return 1 if c.missing else 0


if __name__ == "__main__":
    sys.exit(main())
