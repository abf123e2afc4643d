#!/usr/bin/env python3
"""Download and unpack Stanford's 12-Scenes into the layout sceneloc reads (DEST/<building>_<room>/data/frame-*).

    python scripts/setup_12scenes.py data/12scenes                    # all four buildings, 12 rooms
    python scripts/setup_12scenes.py data/12scenes --buildings apt1

Each archive ``<building>.zip`` holds ``<building>/<room>/`` folders (``info.txt``, ``split.txt``, ``data/``),
on some mirrors as inner ``<room>.zip`` archives. Rooms are renamed ``<building>_<room>`` (as DSAC* names them:
``apt2/living`` and ``apt1/living`` would clash). Downloading, resuming, verification and the command line are
those of ``setup_7scenes.py``; every room is unpacked into a temporary folder, checked (info.txt holds the
intrinsics, split.txt parses, the data folder has frames) and renamed into place; a building counts as set
up once all its rooms are. Licence and terms: https://graphics.stanford.edu/projects/reloc/

Exit codes: 0 done, 2 bad arguments or a file that fails verification, 1 network failure after retries.
"""
from __future__ import annotations

import functools
import json
import os
import re
import shutil
import sys
import tempfile
import zipfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from setup_7scenes import (  # noqa: E402 - the sibling script holds the shared download, checks, loop and CLI
    Dataset,
    SetupError,
    _check_zip,
    run_cli,
    setup_archives,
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


def rooms_already_set_up(dest: Path, building: str) -> list[Path] | None:
    """The building's rooms when its marker lists them and they all exist, else None (set it up again)."""
    m = marker(dest, building)
    if m.exists():
        rooms = [dest / r for r in json.loads(m.read_text())["rooms"]]
        if all(r.is_dir() for r in rooms):
            return rooms
    return None


def unpack_and_mark(archive: Path, dest: Path, building: str) -> list[Path]:
    """:func:`unpack_building`, then the marker naming its rooms (written before the archive is deleted)."""
    rooms = unpack_building(archive, dest, building)
    marker(dest, building).write_text(json.dumps({"rooms": [r.name for r in rooms]}) + "\n")
    return rooms


def room_names(rooms: list[Path]) -> str:
    return f"({', '.join(r.name for r in rooms)})"


TWELVE_SCENES = Dataset(
    prog="setup_12scenes", doc=__doc__, names=BUILDINGS, base_url=BASE_URL, unpack=unpack_and_mark,
    already=rooms_already_set_up, where=room_names, option="--buildings", option_help="comma-separated archive names",
    none_given="none given", not_a_name="is not an archive name",
    dest_help="dataset root to create (room folders go inside)", base_url_help="folder URL holding <building>.zip",
    checksums_help="file of '<sha256 or md5>  <building>.zip' lines")
setup = functools.partial(setup_archives, TWELVE_SCENES)  # setup(dest, buildings, base_url, checksums, ...)


def main(argv: list[str] | None = None) -> int:
    return run_cli(TWELVE_SCENES, argv)


if __name__ == "__main__":
    sys.exit(main())
