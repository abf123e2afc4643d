#!/usr/bin/env python3
"""Download and unpack Cambridge Landmarks (PoseNet) into the layout sceneloc reads (DEST/<scene>/dataset_*.txt).

    python scripts/setup_cambridge.py data/cambridge                         # all five scenes
    python scripts/setup_cambridge.py data/cambridge --scenes KingsCollege,ShopFacade

Each archive ``<scene>.zip`` (University of Cambridge repository) holds ``<scene>/`` with ``dataset_train.txt``,
``dataset_test.txt``, ``reconstruction.nvm`` and the ``seqN/`` image folders. Downloading, resuming and
verification are those of ``setup_7scenes.py`` (HTTP Range, announced size, CRC-32 of every member,
optional ``--checksums``); unpacking goes into a temporary folder renamed at the end, so DEST/<scene> is
complete or absent, and the unpacked scene is checked: its split files parse and every image they list
exists. The dataset's licence (CC BY-NC-SA 4.0) is on https://www.repository.cam.ac.uk/handle/1810/251342

Exit codes: 0 done, 2 bad arguments or a file that fails verification, 1 network failure after retries.
Only the standard library (and tqdm, when present).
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

BASE_URL = "https://www.repository.cam.ac.uk/bitstream/handle/1810"
# the repository's item number of each scene's archive
HANDLES = {"KingsCollege": "251342", "OldHospital": "251340", "ShopFacade": "251336", "StMarysChurch": "251294",
           "GreatCourt": "251291"}
MARKER = ".sceneloc_setup.json"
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


def setup(dest: Path, scenes: list[str], base_url: str = BASE_URL, checksums: dict[str, str] | None = None,
          keep_zips: bool = False, retries: int = 5, retry_wait_s: float = 3.0, timeout: float = 60.0,
          progress: bool = True) -> list[Path]:
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    done = []
    for scene in scenes:
        target = dest / scene
        if (target / MARKER).exists():
            print(f"{scene}: already set up in {target}")
            done.append(target)
            continue
        archive = dest / ".downloads" / f"{scene}.zip"
        download(scene_url(base_url, scene), archive, retries=retries, retry_wait_s=retry_wait_s, timeout=timeout,
                 progress=progress)
        expected = (checksums or {}).get(archive.name)
        if expected:
            verify_digest(archive, expected)
        unpack_scene(archive, dest, scene)
        if not keep_zips:
            archive.unlink()
        print(f"{scene}: ready in {target}")
        done.append(target)
    return done


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("dest", help="dataset root to create (scene folders go inside)")
    p.add_argument("--scenes", default=",".join(HANDLES), help="comma-separated scene names")
    p.add_argument("--base-url", default=BASE_URL, help="the repository, or a folder URL holding <scene>.zip")
    p.add_argument("--checksums", default=None, help="file of '<sha256 or md5>  <scene>.zip' lines to verify against")
    p.add_argument("--keep-zips", action="store_true", help="keep the downloaded archives after unpacking")
    p.add_argument("--retries", type=int, default=5, help="retries per archive after a failed transfer")
    p.add_argument("--retry-wait", type=float, default=3.0, help="seconds before the first retry (grows linearly)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds without data before a transfer is retried")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    try:
        if not scenes:
            raise SetupError("--scenes: no scene given")
        for s in scenes:
            if not re.fullmatch(r"[A-Za-z0-9_-]+", s):
                raise SetupError(f"--scenes: {s!r} is not a scene name")
        checksums = read_checksums(Path(args.checksums)) if args.checksums else None
        setup(Path(args.dest), scenes, args.base_url, checksums, args.keep_zips, args.retries, args.retry_wait,
              args.timeout, progress=not args.quiet)
    except SetupError as e:
        print(f"setup_cambridge: error: {e}", file=sys.stderr)
        return 2
    except NetworkError as e:
        print(f"setup_cambridge: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("setup_cambridge: interrupted (run again to resume)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
