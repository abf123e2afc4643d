#!/usr/bin/env python3
"""Download and unpack Cambridge Landmarks (PoseNet) into the layout sceneloc reads (DEST/<scene>/dataset_*.txt).

    python scripts/setup_cambridge.py data/cambridge                         # all five scenes
    python scripts/setup_cambridge.py data/cambridge --scenes KingsCollege,ShopFacade

Each archive ``<scene>.zip`` (University of Cambridge repository) holds ``<scene>/`` with ``dataset_train.txt``,
``dataset_test.txt``, ``reconstruction.nvm`` and the ``seqN/`` image folders. Downloading, resuming,
verification and the command line are those of ``setup_7scenes.py`` (HTTP Range, announced size, CRC-32 of
every member, optional ``--checksums``); unpacking goes into a temporary folder renamed at the end, so
DEST/<scene> is complete or absent, and the unpacked scene is checked: its split files parse and every image
they list exists. The dataset's licence (CC BY-NC-SA 4.0) is on https://www.repository.cam.ac.uk/handle/1810/251342

Exit codes: 0 done, 2 bad arguments or a file that fails verification, 1 network failure after retries.
Only the standard library (and tqdm, when present).
"""
from __future__ import annotations

import functools
import json
import os
import shutil
import sys
import tempfile
import zipfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from setup_7scenes import (  # noqa: E402 - the sibling script holds the shared download, checks, loop and CLI
    MARKER,
    Dataset,
    SetupError,
    _check_zip,
    run_cli,
    setup_archives,
)

BASE_URL = "https://www.repository.cam.ac.uk/bitstream/handle/1810"
# the repository's item number of each scene's archive
HANDLES = {"KingsCollege": "251342", "OldHospital": "251340", "ShopFacade": "251336", "StMarysChurch": "251294",
           "GreatCourt": "251291"}
SPLITS = ("dataset_train.txt", "dataset_test.txt")


def scene_url(base_url: str, scene: str) -> str:
    """The default repository has one folder per scene; any other ``--base-url`` serves ``<scene>.zip`` directly."""
    base = base_url.rstrip("/")
    if base == BASE_URL and scene in HANDLES:
        return f"{base}/{HANDLES[scene]}/{scene}.zip"
    return f"{base}/{scene}.zip"


def check_scene(folder: Path, archive: Path) -> int:
    """The split files' image lines (3 header lines first) name images that exist; returns their count."""
    count = 0
    for split in SPLITS:
        path = folder / split
        if not path.exists():
            raise SetupError(f"{archive}: {folder.name}/{split} missing")
        for i, line in enumerate(path.read_text(errors="replace").splitlines()[3:], 4):
            if not line.strip():
                continue
            name = line.split()[0]
            if len(line.split()) != 8 or ".." in Path(name).parts:
                raise SetupError(f"{archive}: {folder.name}/{split}:{i}: expected 'seqN/frameNNNNN.png X Y Z W P Q R'")
            if not (folder / name).is_file():
                raise SetupError(f"{archive}: {folder.name}/{split}:{i}: image {name} is not in the archive")
            count += 1
    if not (folder / "reconstruction.nvm").exists():
        raise SetupError(f"{archive}: {folder.name}/reconstruction.nvm missing (it holds the focal lengths)")
    return count


def unpack_scene(archive: Path, root: Path, scene: str) -> Path:
    target = root / scene
    tmp = Path(tempfile.mkdtemp(prefix=f".{scene}.unpack-", dir=root))
    try:
        try:
            zf = zipfile.ZipFile(archive)
        except zipfile.BadZipFile:
            raise SetupError(f"{archive}: not a zip archive (corrupt download; delete it and run again)") from None
        with zf:
            _check_zip(zf, str(archive))
            zf.extractall(tmp)
        folder = tmp / scene if (tmp / scene).is_dir() else tmp
        images = check_scene(folder, archive)
        (folder / MARKER).write_text(json.dumps({"archive": archive.name, "images": images}, indent=2) + "\n")
        if target.exists():
            shutil.rmtree(target)
        os.replace(folder, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def _unpack_one(archive: Path, root: Path, scene: str) -> list[Path]:
    return [unpack_scene(archive, root, scene)]


CAMBRIDGE = Dataset(prog="setup_cambridge", doc=__doc__, names=tuple(HANDLES), base_url=BASE_URL, unpack=_unpack_one,
                    url=scene_url, base_url_help="the repository, or a folder URL holding <scene>.zip")
setup = functools.partial(setup_archives, CAMBRIDGE)  # setup(dest, scenes, base_url, checksums, ...)


def main(argv: list[str] | None = None) -> int:
    return run_cli(CAMBRIDGE, argv)


if __name__ == "__main__":
    sys.exit(main())
