#!/usr/bin/env python3
"""Download and unpack Microsoft's 7-Scenes into the layout sceneloc reads (DEST/<scene>/seq-XX/frame-*).

    python scripts/setup_7scenes.py data/7scenes                     # all seven scenes
    python scripts/setup_7scenes.py data/7scenes --scenes chess,fire

Each archive ``<scene>.zip`` holds ``<scene>/seq-XX.zip`` inner archives plus the split files. Downloads go to
``DEST/.downloads/<scene>.zip.part`` and resume where they stopped (HTTP Range; a server that ignores Range
restarts the file). A finished download is checked against the size the server announced, the CRC-32 of
every member of the outer and inner archives, and, with ``--checksums FILE`` (lines ``<sha256 or md5>  <scene>.zip``),
its digest. Unpacking goes into a temporary folder renamed at the end, so DEST/<scene> is either complete or
absent; a scene already set up is skipped. The 7-Scenes licence (research use) is on the project page:
https://www.microsoft.com/en-us/research/project/rgb-d-dataset-7-scenes/

The download, the checks, the loop over archives and the command line below are shared with
``setup_cambridge.py`` and ``setup_12scenes.py`` (:class:`Dataset`, :func:`setup_archives`, :func:`run_cli`).

Exit codes: 0 done, 2 bad arguments or a file that fails verification, 1 network failure after retries.
Only the standard library (and tqdm, when present, for progress bars).
"""
from __future__ import annotations

import argparse
import functools
import hashlib
import http.client
import json
import os
import re
import shutil
import sys
import tempfile
import time
import urllib.error
import urllib.request
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

DEFAULT_BASE_URL = "https://download.microsoft.com/download/2/8/5/28564B23-0828-408F-8631-23B1EFF1DAC8"
SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
MARKER = ".sceneloc_setup.json"
CHUNK = 1 << 20


class SetupError(Exception):
    """A problem the user must fix (bad argument, failed verification): one line, exit 2."""


class NetworkError(Exception):
    """The download did not complete after all retries: exit 1."""


def _progress(total: int | None, initial: int, desc: str):
    try:
        from tqdm import tqdm
    except ImportError:  # progress is optional for a stand-alone tool
        return None
    return tqdm(total=total, initial=initial, unit="B", unit_scale=True, unit_divisor=1024, desc=desc)


# --- download --------------------------------------------------------------------------------------

def _content_range_total(value: str | None) -> tuple[int | None, int | None]:
    """(start, total) from ``Content-Range: bytes START-END/TOTAL`` (or ``bytes */TOTAL``)."""
    if not value:
        return None, None
    m = re.fullmatch(r"\s*bytes\s+(?:(\d+)-\d+|\*)/(\d+|\*)\s*", value)
    if not m:
        return None, None
    start = int(m.group(1)) if m.group(1) is not None else None
    total = int(m.group(2)) if m.group(2) != "*" else None
    return start, total


def _fetch_once(url: str, part: Path, timeout: float, progress: bool) -> int | None:
    """One request that appends to ``part`` from its current size; returns the file's total size if known.

    Raises ``urllib.error.URLError`` / ``OSError`` / ``http.client.HTTPException`` on transfer problems
    (the caller retries).
    """
    have = part.stat().st_size if part.exists() else 0
    req = urllib.request.Request(url, headers={"User-Agent": "sceneloc-setup/1"})
    if have:
        req.add_header("Range", f"bytes={have}-")
    try:
        resp = urllib.request.urlopen(req, timeout=timeout)
    except urllib.error.HTTPError as e:
        if e.code == 416:  # nothing left to send: complete if the server's total matches what we have
            _, total = _content_range_total(e.headers.get("Content-Range"))
            if total is not None and total == have:
                return total
            part.unlink(missing_ok=True)  # our partial file does not fit the server's: start over
            raise urllib.error.URLError(f"range {have}- not satisfiable; restarting") from None
        if e.code == 404:
            raise SetupError(f"{url}: not found (HTTP 404); check --base-url and the scene name") from None
        raise
    with resp:
        if resp.status == 206:
            start, total = _content_range_total(resp.headers.get("Content-Range"))
            if start != have:
                part.unlink(missing_ok=True)
                raise urllib.error.URLError(f"server resumed at byte {start}, not {have}; restarting")
            mode = "ab"
        else:  # 200: the server ignored Range (or we asked for everything): write from the start
            length = resp.headers.get("Content-Length")
            total = int(length) if length is not None else None
            have, mode = 0, "wb"
        bar = _progress(total, have, part.name.removesuffix(".part")) if progress else None
        try:
            with open(part, mode) as f:
                while True:
                    chunk = resp.read(CHUNK)
                    if not chunk:
                        break
                    f.write(chunk)
                    if bar is not None:
                        bar.update(len(chunk))
        finally:
            if bar is not None:
                bar.close()
    size = part.stat().st_size
    if total is not None and size < total:
        raise http.client.IncompleteRead(b"", total - size)
    return total


def download(url: str, dest: Path, retries: int = 5, retry_wait_s: float = 3.0, timeout: float = 60.0,
             progress: bool = True) -> Path:
    """Download ``url`` to ``dest`` (resuming ``dest.part``); verifies the announced size; returns ``dest``."""
    dest = Path(dest)
    if dest.exists():
        return dest
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    last: Exception | None = None
    for attempt in range(retries + 1):
        try:
            total = _fetch_once(url, part, timeout, progress)
        except (urllib.error.URLError, OSError, http.client.HTTPException) as e:
            last = e
            if attempt < retries:
                time.sleep(retry_wait_s * (attempt + 1))
            continue
        size = part.stat().st_size
        if total is not None and size != total:
            raise SetupError(f"{part}: {size} bytes but the server announced {total}")
        os.replace(part, dest)
        return dest
    raise NetworkError(f"{url}: download failed after {retries + 1} attempts ({type(last).__name__}: {last}); "
                       f"run again to resume from {part}")


# --- verification ----------------------------------------------------------------------------------

def file_digest(path: Path, algorithm: str) -> str:
    h = hashlib.new(algorithm)
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def read_checksums(path: Path) -> dict[str, str]:
    """``{file name: hex digest}`` from ``sha256sum`` / ``md5sum`` style lines."""
    out = {}
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise SetupError(f"{path}: cannot read checksums ({e.strerror})") from None
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        m = re.fullmatch(r"\s*([0-9a-fA-F]{32}|[0-9a-fA-F]{64})\s+\*?(\S+)\s*", line)
        if not m:
            raise SetupError(f"{path}:{i}: expected '<md5 or sha256 hex>  <file name>'")
        out[Path(m.group(2)).name] = m.group(1).lower()
    return out


def verify_digest(path: Path, expected: str) -> None:
    algorithm = "md5" if len(expected) == 32 else "sha256"
    got = file_digest(path, algorithm)
    if got != expected:
        raise SetupError(f"{path}: {algorithm} {got} does not match the expected {expected} (corrupt download; "
                         f"delete it and run again)")


def _check_zip(zf: zipfile.ZipFile, what: str) -> None:
    """CRC-32 of every member, and no member that would land outside the target folder."""
    for info in zf.infolist():
        name = info.filename
        if name.startswith("/") or ".." in Path(name).parts:
            raise SetupError(f"{what}: unsafe member path {name!r}")
    bad = zf.testzip()
    if bad is not None:
        raise SetupError(f"{what}: CRC check failed for member {bad!r} (corrupt archive; delete it and run again)")


# --- unpacking -------------------------------------------------------------------------------------

def unpack_scene(archive: Path, root: Path, scene: str) -> Path:
    """Unpack ``<scene>.zip`` and its inner ``seq-XX.zip`` into ``root/<scene>`` (atomically, by rename)."""
    target = root / scene
    tmp = Path(tempfile.mkdtemp(prefix=f".{scene}.unpack-", dir=root))
    try:
        try:
            outer = zipfile.ZipFile(archive)
        except zipfile.BadZipFile:
            raise SetupError(f"{archive}: not a zip archive (corrupt download; delete it and run again)") from None
        with outer:
            _check_zip(outer, str(archive))
            outer.extractall(tmp)
        folder = tmp / scene
        if not folder.is_dir():  # some mirrors pack the scene's files at the top level
            folder = tmp
        inner = sorted(folder.glob("seq-*.zip"))
        for z in inner:
            try:
                zf = zipfile.ZipFile(z)
            except zipfile.BadZipFile:
                raise SetupError(f"{archive}: inner archive {z.name} is not a zip (corrupt archive)") from None
            with zf:
                _check_zip(zf, f"{archive}:{z.name}")
                zf.extractall(folder)
            z.unlink()
            seq = folder / z.stem
            if not seq.is_dir():  # members without the seq-XX/ prefix
                raise SetupError(f"{archive}: {z.name} did not unpack into {z.stem}/")
        for split in ("TrainSplit.txt", "TestSplit.txt"):
            path = folder / split
            if not path.exists():
                raise SetupError(f"{archive}: {scene}/{split} missing")
            for line in path.read_text().split():
                m = re.fullmatch(r"sequence(\d+)", line.strip(), re.IGNORECASE)
                if m and not (folder / f"seq-{int(m.group(1)):02d}").is_dir():
                    raise SetupError(f"{archive}: {split} lists {line.strip()} but seq-{int(m.group(1)):02d} is not in the archive")
        frames = sum(1 for _ in folder.glob("seq-*/frame-*.color.*"))
        (folder / MARKER).write_text(json.dumps({"archive": archive.name, "sequences": len(inner),
                                                 "frames": frames}, indent=2) + "\n")
        if target.exists():
            shutil.rmtree(target)
        os.replace(folder, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


# --- the loop and command line every setup script shares --------------------------------------------

def archive_url(base_url: str, name: str) -> str:
    """``<base_url>/<name>.zip``: a folder URL holding one archive per name."""
    return f"{base_url.rstrip('/')}/{name}.zip"


def marked_scene(dest: Path, name: str) -> list[Path] | None:
    """``[dest/<name>]`` when that folder holds the marker :func:`unpack_scene` writes last, else None."""
    target = dest / name
    return [target] if (target / MARKER).exists() else None


def in_folder(folders: list[Path]) -> str:
    return f"in {folders[0]}"


class Dataset(NamedTuple):
    """What one setup script adds to the shared loop (:func:`setup_archives`) and command line (:func:`run_cli`).

    The archives are ``<name>.zip``, one per scene (or per building); the strings are the command line's help
    and its error messages, the defaults those of a dataset of scenes. A NamedTuple, not a dataclass: the tests
    load these scripts by file path, outside ``sys.modules``, where ``@dataclass`` fails on Python 3.11.
    """

    prog: str  # the prefix of error lines: "setup_7scenes"
    doc: str  # the script's docstring: its first paragraph is the --help description
    names: tuple[str, ...]  # every archive: the default of ``option``
    base_url: str
    unpack: Callable[[Path, Path, str], list[Path]]  # (archive, dest, name) -> the folders made, checked
    url: Callable[[str, str], str] = archive_url  # (base_url, name) -> the archive's URL
    already: Callable[[Path, str], list[Path] | None] = marked_scene  # (dest, name) -> its folders if set up
    where: Callable[[list[Path]], str] = in_folder  # the folders, as messages name them
    option: str = "--scenes"
    option_help: str = "comma-separated scene names"
    none_given: str = "no scene given"
    not_a_name: str = "is not a scene name"
    dest_help: str = "dataset root to create (scene folders go inside)"
    base_url_help: str = "folder URL holding <scene>.zip"
    checksums_help: str = "file of '<sha256 or md5>  <scene>.zip' lines to verify against"


def setup_archives(dataset: Dataset, dest: Path, names: list[str], base_url: str | None = None,
                   checksums: dict[str, str] | None = None, keep_zips: bool = False, retries: int = 5,
                   retry_wait_s: float = 3.0, timeout: float = 60.0, progress: bool = True) -> list[Path]:
    """Download, verify and unpack each archive not set up already; returns the folders, in order."""
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    base_url = dataset.base_url if base_url is None else base_url
    done = []
    for name in names:
        found = dataset.already(dest, name)
        if found is not None:
            print(f"{name}: already set up {dataset.where(found)}")
            done += found
            continue
        archive = dest / ".downloads" / f"{name}.zip"
        download(dataset.url(base_url, name), archive, retries=retries, retry_wait_s=retry_wait_s, timeout=timeout,
                 progress=progress)
        expected = (checksums or {}).get(archive.name)
        if expected:
            verify_digest(archive, expected)
        made = dataset.unpack(archive, dest, name)
        if not keep_zips:
            archive.unlink()
        print(f"{name}: ready {dataset.where(made)}")
        done += made
    return done


def run_cli(dataset: Dataset, argv: list[str] | None = None) -> int:
    """A setup script's ``main``: parse the command line, set up, and turn errors into one line and an exit code."""
    p = argparse.ArgumentParser(description=dataset.doc.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("dest", help=dataset.dest_help)
    p.add_argument(dataset.option, default=",".join(dataset.names), help=dataset.option_help)
    p.add_argument("--base-url", default=dataset.base_url, help=dataset.base_url_help)
    p.add_argument("--checksums", default=None, help=dataset.checksums_help)
    p.add_argument("--keep-zips", action="store_true", help="keep the downloaded archives after unpacking")
    p.add_argument("--retries", type=int, default=5, help="retries per archive after a failed transfer")
    p.add_argument("--retry-wait", type=float, default=3.0, help="seconds before the first retry (grows linearly)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds without data before a transfer is retried")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    names = [s.strip() for s in getattr(args, dataset.option.removeprefix("--")).split(",") if s.strip()]
    try:
        if not names:
            raise SetupError(f"{dataset.option}: {dataset.none_given}")
        for s in names:
            if not re.fullmatch(r"[A-Za-z0-9_-]+", s):
                raise SetupError(f"{dataset.option}: {s!r} {dataset.not_a_name}")
        checksums = read_checksums(Path(args.checksums)) if args.checksums else None
        setup_archives(dataset, Path(args.dest), names, args.base_url, checksums, args.keep_zips, args.retries,
                       args.retry_wait, args.timeout, progress=not args.quiet)
    except SetupError as e:
        print(f"{dataset.prog}: error: {e}", file=sys.stderr)
        return 2
    except NetworkError as e:
        print(f"{dataset.prog}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{dataset.prog}: interrupted (run again to resume)", file=sys.stderr)
        return 130
    return 0


# --- 7-Scenes -------------------------------------------------------------------------------------

def _unpack_one(archive: Path, root: Path, scene: str) -> list[Path]:
    return [unpack_scene(archive, root, scene)]


SEVEN_SCENES = Dataset(prog="setup_7scenes", doc=__doc__, names=SCENES, base_url=DEFAULT_BASE_URL,
                       unpack=_unpack_one)
setup = functools.partial(setup_archives, SEVEN_SCENES)  # setup(dest, scenes, base_url, checksums, ...)


def main(argv: list[str] | None = None) -> int:
    return run_cli(SEVEN_SCENES, argv)


if __name__ == "__main__":
    sys.exit(main())
