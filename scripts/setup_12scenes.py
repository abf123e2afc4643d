#!/usr/bin/env python3
"""Download and unpack Stanford's 12-Scenes into the layout sceneloc reads (DEST/<building>_<room>/data/frame-*).

    python scripts/setup_12scenes.py data/12scenes                    # all four buildings, 12 rooms
    python scripts/setup_12scenes.py data/12scenes --buildings apt1

Each archive ``<building>.zip`` holds ``<building>/<room>/`` folders (``info.txt``, ``split.txt``, ``data/``),
on some mirrors as inner ``<room>.zip`` archives. Rooms are renamed ``<building>_<room>`` (as DSAC* names them:
``apt2/living`` and ``apt1/living`` would clash). Downloading, resuming and verification are those of
``setup_7scenes.py``; every room is unpacked into a temporary folder, checked (info.txt holds the
intrinsics, split.txt parses, the data folder has frames) and renamed into place; a building counts as set
up once all its rooms are. Licence and terms: https://graphics.stanford.edu/projects/reloc/

Exit codes: 0 done, 2 bad arguments or a file that fails verification, 1 network failure after retries.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import sys
import tempfile
import zipfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from setup_7scenes import (  # noqa: E402 - the sibling script holds the shared download and checks
    NetworkError,
    SetupError,
    _check_zip,
    download,
    read_checksums,
    verify_digest,
)

BASE_URL = "http://graphics.stanford.edu/projects/reloc/data"
BUILDINGS = ("apt1", "apt2", "office1", "office2")
INFO_KEYS = ("m_colorWidth", "m_colorHeight", "m_calibrationColorIntrinsic", "m_calibrationDepthIntrinsic")
SPLIT_RE = re.compile(r"^\s*sequence\d+\s+\[frames=\d+\]\s+\[start=\d+\s*;\s*end=\d+\]\s*$")


def marker(dest: Path, building: str) -> Path:
    return dest / ".downloads" / f"{building}.done.json"


def check_room(room: Path, archive: Path) -> int:
    """info.txt has the intrinsics, split.txt parses, data/ has frames with poses; returns the frame count."""
    what = f"{archive}: {room.parent.name}/{room.name}"
    info = room / "info.txt"
    if not info.exists():
        raise SetupError(f"{what}/info.txt missing")
    keys = {line.split("=")[0].strip() for line in info.read_text(errors="replace").splitlines() if "=" in line}
    missing = [k for k in INFO_KEYS if k not in keys]
    if missing:
        raise SetupError(f"{what}/info.txt lacks {', '.join(missing)}")
    split = room / "split.txt"
    if not split.exists():
        raise SetupError(f"{what}/split.txt missing")
    for i, line in enumerate(split.read_text(errors="replace").splitlines(), 1):
        if line.strip() and not SPLIT_RE.match(line):
            raise SetupError(f"{what}/split.txt:{i}: expected 'sequenceK [frames=N]  [start=A ; end=B]'")
    colors = sorted((room / "data").glob("frame-*.color.jpg"))
    if not colors:
        raise SetupError(f"{what}/data has no frame-XXXXXX.color.jpg")
    for c in colors:
        if not c.with_name(c.name.replace(".color.jpg", ".pose.txt")).exists():
            raise SetupError(f"{what}/data/{c.name} has no pose file")
    return len(colors)


def unpack_building(archive: Path, dest: Path, building: str) -> list[Path]:
    tmp = Path(tempfile.mkdtemp(prefix=f".{building}.unpack-", dir=dest))
    try:
        try:
            zf = zipfile.ZipFile(archive)
        except zipfile.BadZipFile:
            raise SetupError(f"{archive}: not a zip archive (corrupt download; delete it and run again)") from None
        with zf:
            _check_zip(zf, str(archive))
            zf.extractall(tmp)
        folder = tmp / building if (tmp / building).is_dir() else tmp
        for inner in sorted(folder.glob("*.zip")):  # mirrors that pack each room again
            try:
                izf = zipfile.ZipFile(inner)
            except zipfile.BadZipFile:
                raise SetupError(f"{archive}: inner archive {inner.name} is not a zip (corrupt archive)") from None
            with izf:
                _check_zip(izf, f"{archive}:{inner.name}")
                izf.extractall(folder)
            inner.unlink()
        rooms = sorted(p for p in folder.iterdir() if p.is_dir() and (p / "data").is_dir())
        if not rooms:
            raise SetupError(f"{archive}: no <room>/data folders inside")
        frames = {room.name: check_room(room, archive) for room in rooms}
        out = []
        for room in rooms:
            target = dest / f"{building}_{room.name}"
            (room / ".sceneloc_setup.json").write_text(json.dumps({"archive": archive.name,
                                                                   "frames": frames[room.name]}, indent=2) + "\n")
            if target.exists():
                shutil.rmtree(target)
            os.replace(room, target)
            out.append(target)
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def setup(dest: Path, buildings: list[str], base_url: str = BASE_URL, checksums: dict[str, str] | None = None,
          keep_zips: bool = False, retries: int = 5, retry_wait_s: float = 3.0, timeout: float = 60.0,
          progress: bool = True) -> list[Path]:
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    done = []
    for building in buildings:
        m = marker(dest, building)
        if m.exists():
            rooms = [dest / r for r in json.loads(m.read_text())["rooms"]]
            if all(r.is_dir() for r in rooms):
                print(f"{building}: already set up ({', '.join(r.name for r in rooms)})")
                done += rooms
                continue
        archive = dest / ".downloads" / f"{building}.zip"
        download(f"{base_url.rstrip('/')}/{building}.zip", archive, retries=retries, retry_wait_s=retry_wait_s,
                 timeout=timeout, progress=progress)
        expected = (checksums or {}).get(archive.name)
        if expected:
            verify_digest(archive, expected)
        rooms = unpack_building(archive, dest, building)
        m.write_text(json.dumps({"rooms": [r.name for r in rooms]}) + "\n")
        if not keep_zips:
            archive.unlink()
        print(f"{building}: ready ({', '.join(r.name for r in rooms)})")
        done += rooms
    return done


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("dest", help="dataset root to create (room folders go inside)")
    p.add_argument("--buildings", default=",".join(BUILDINGS), help="comma-separated archive names")
    p.add_argument("--base-url", default=BASE_URL, help="folder URL holding <building>.zip")
    p.add_argument("--checksums", default=None, help="file of '<sha256 or md5>  <building>.zip' lines")
    p.add_argument("--keep-zips", action="store_true", help="keep the downloaded archives after unpacking")
    p.add_argument("--retries", type=int, default=5, help="retries per archive after a failed transfer")
    p.add_argument("--retry-wait", type=float, default=3.0, help="seconds before the first retry (grows linearly)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds without data before a transfer is retried")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    buildings = [s.strip() for s in args.buildings.split(",") if s.strip()]
    try:
        if not buildings:
            raise SetupError("--buildings: none given")
        for b in buildings:
            if not re.fullmatch(r"[A-Za-z0-9_-]+", b):
                raise SetupError(f"--buildings: {b!r} is not an archive name")
        checksums = read_checksums(Path(args.checksums)) if args.checksums else None
        setup(Path(args.dest), buildings, args.base_url, checksums, args.keep_zips, args.retries, args.retry_wait,
              args.timeout, progress=not args.quiet)
    except SetupError as e:
        print(f"setup_12scenes: error: {e}", file=sys.stderr)
        return 2
    except NetworkError as e:
        print(f"setup_12scenes: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("setup_12scenes: interrupted (run again to resume)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
