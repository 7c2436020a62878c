#!/usr/bin/env python3
"""Checks the integrity record of ivpost archives (certificates, checkpoints), without ivpost.

Usage:
    /usr/bin/python3 tools/archive_integrity.py FILE...

The record `<archive>/ivpost_integrity` is "ivpost-integrity 1\\nsha256 HEX\\n"; HEX is SHA-256
(FIPS 180-4) of the line "ivpost-integrity 1\\n" followed by every other record of the zip sorted
by name, each as u64le(len(name)) name u64le(len(data)) data, names taken inside the archive
folder (ivpost/io/verified_archive.h, docs/certificates.md). Prints one line per file:
"FILE: ok", "FILE: unverified (no integrity record)" or "FILE: corrupt: ...".
Exit status 1 when any file is corrupt, else 0. Needs only the standard library.
"""

import hashlib
import struct
import sys
import zipfile

RECORD = "ivpost_integrity"
MAX_VERSION = 1


def check(path):
    """(ok, message) for one file."""
    try:
        with zipfile.ZipFile(path) as z:
            records = {}
            for info in z.infolist():
                _, _, name = info.filename.partition("/")
                records[name] = z.read(info)  # zipfile also checks each record's CRC-32
    except (OSError, zipfile.BadZipFile, zipfile.LargeZipFile, EOFError) as e:
        return False, f"corrupt: unreadable archive ({e})"
    if RECORD not in records:
        return True, "unverified (no integrity record)"
    lines = records.pop(RECORD).decode("ascii", "replace").split()
    if len(lines) != 4 or lines[0] != "ivpost-integrity" or lines[2] != "sha256":
        return False, "corrupt: the integrity record is unreadable"
    version = int(lines[1]) if lines[1].isdigit() else 0
    if version > MAX_VERSION:
        return False, f"format {version} is newer than this tool reads (max {MAX_VERSION})"
    h = hashlib.sha256(f"ivpost-integrity {version}\n".encode())
    for name in sorted(records, key=lambda n: n.encode()):
        data = records[name]
        h.update(struct.pack("<Q", len(name.encode())) + name.encode())
        h.update(struct.pack("<Q", len(data)) + data)
    if h.hexdigest() != lines[3]:
        return False, f"corrupt: checksum mismatch (integrity format {version})"
    return True, "ok"


def main(argv):
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        return 0 if argv else 2
    bad = 0
    for path in argv:
        ok, message = check(path)
        print(f"{path}: {message}")
        bad += not ok
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
