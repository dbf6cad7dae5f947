"""Where datasets, experts, checkpoints and trial records live: a local path or an object-store URI.

A *ref* is a string: an absolute local path, or a URI that ``pyarrow.fs`` opens (``s3://bucket/key``,
``gs://bucket/key``; an S3-compatible server through ``AWS_ENDPOINT_URL``). Code that writes goes
through :func:`publish` / :func:`write_bytes`; code that reads a folder calls :func:`local`, which is
the path itself for local storage and, for a URI, a copy in this node's cache (``ICPRL_CACHE``,
default ``~/.cache/icprl``) downloaded once. Datasets and experts are content-addressed (their folder
name is the hash of what made them), so a cached copy never goes stale; checkpoints are read
through :func:`read_bytes`, never cached.

A folder on an object store counts as complete when its ``last`` file (a dataset's or expert's
``manifest.json``) exists: :func:`publish` uploads every other file first and that one last, since an
object store has no atomic folder rename.
"""

from __future__ import annotations

import functools
import io as _io
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import pyarrow.fs as pafs
import torch


class StorageError(ValueError):
    """A storage ref that cannot be opened or a folder that is missing or incomplete (names it)."""


def is_uri(ref: str | Path) -> bool:
    return "://" in str(ref) and not str(ref).startswith("file://")


def root(storage: str | Path) -> str:
    """The canonical ref of a ``storage`` setting: an absolute path, or the URI without a trailing /."""
    s = str(storage)
    if s.startswith("file://"):
        s = s[len("file://") :]
    if not is_uri(s):
        if not Path(s).is_absolute():
            # Ray runs trials in working folders of their own: a relative path would mean a
            # different folder in every process (icprl.locations resolves it once, at the CLI)
            raise StorageError(f"storage {s!r} is a relative path; resolve it first (icprl.locations.resolve_path)")
        return str(Path(s).resolve())
    if "?" in s:
        raise StorageError(
            f"storage {s!r}: query parameters are not supported; name an S3-compatible endpoint with "
            "AWS_ENDPOINT_URL and credentials with the usual AWS_* variables"
        )
    return s.rstrip("/")


def join(ref: str | Path, *parts: str) -> str:
    if not is_uri(ref):
        return str(Path(ref, *parts))
    return "/".join([str(ref).rstrip("/"), *(p.strip("/") for p in parts)])


def name(ref: str | Path) -> str:
    """The last component of a ref (a dataset's or expert's hash)."""
    return str(ref).rstrip("/").rsplit("/", 1)[-1]


def filesystem(ref: str | Path) -> tuple[pafs.FileSystem, str]:
    """``(filesystem, path inside it)`` of a ref. A bucket's filesystem is opened once per process:
    opening an S3 URI asks the store for the bucket's region, a round trip every call would repeat."""
    if not is_uri(ref):
        return pafs.LocalFileSystem(), str(Path(ref).resolve())
    scheme, rest = str(ref).split("://", 1)
    try:
        if scheme in _BUCKET_SCHEMES:  # their paths are ``bucket/key``, the URI without its scheme
            return _bucket_filesystem(scheme, rest.split("/", 1)[0]), rest.rstrip("/")
        return pafs.FileSystem.from_uri(str(ref))
    except Exception as e:  # noqa: BLE001 - pyarrow raises several kinds for a bad URI
        raise StorageError(f"storage {ref!r}: cannot open it ({e})") from e


_BUCKET_SCHEMES = ("s3", "gs", "gcs")


@functools.cache
def _bucket_filesystem(scheme: str, bucket: str) -> pafs.FileSystem:
    return pafs.FileSystem.from_uri(f"{scheme}://{bucket}")[0]


def exists(ref: str | Path) -> bool:
    fs, path = filesystem(ref)
    return fs.get_file_info(path).type != pafs.FileType.NotFound


def read_bytes(ref: str | Path) -> bytes:
    fs, path = filesystem(ref)
    try:
        with fs.open_input_stream(path) as f:
            return f.read()
    except FileNotFoundError as e:
        raise StorageError(f"{ref}: no such file") from e


def write_bytes(ref: str | Path, data: bytes) -> None:
    """Write a whole file so that a reader sees the old one or the new one, never a part: a rename
    on a local disk, a single PUT on an object store."""
    if not is_uri(ref):
        p = Path(ref)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(f".{p.name}.{os.getpid()}.{uuid.uuid4().hex[:6]}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, p)
        return
    fs, path = filesystem(ref)
    with fs.open_output_stream(path) as f:
        f.write(data)


def delete(ref: str | Path) -> None:
    """Remove a folder and everything under it (nothing if it is missing)."""
    if not is_uri(ref):
        shutil.rmtree(ref, ignore_errors=True)
        return
    fs, path = filesystem(ref)
    if fs.get_file_info(path).type == pafs.FileType.Directory:
        fs.delete_dir(path)


def subdirs(ref: str | Path) -> list[str]:
    """Names of the folders directly under ``ref`` (empty if it is missing)."""
    fs, path = filesystem(ref)
    infos = fs.get_file_info(pafs.FileSelector(path, allow_not_found=True))
    return sorted(i.base_name for i in infos if i.type == pafs.FileType.Directory)


def usage(ref: str | Path) -> tuple[int, float]:
    """``(bytes, newest modification time as a Unix time)`` of every file under ``ref`` (0, 0 if missing)."""
    fs, path = filesystem(ref)
    infos = fs.get_file_info(pafs.FileSelector(path, recursive=True, allow_not_found=True))
    sizes = [(i.size or 0, i.mtime.timestamp() if i.mtime else 0.0) for i in infos if i.type == pafs.FileType.File]
    return sum(b for b, _ in sizes), max((t for _, t in sizes), default=0.0)


def files(ref: str | Path, suffix: str = "") -> list[str]:
    """Refs of the files directly under ``ref`` whose names end with ``suffix``, sorted."""
    fs, path = filesystem(ref)
    infos = fs.get_file_info(pafs.FileSelector(path, allow_not_found=True))
    return sorted(
        join(ref, i.base_name) for i in infos if i.type == pafs.FileType.File and i.base_name.endswith(suffix)
    )


def publish(local_dir: str | Path, ref: str, last: str | None = None) -> str:
    """Upload the folder ``local_dir`` to ``ref``, its file ``last`` after all the others (the mark
    that the folder is complete). For a local ref the folder must already be there."""
    if not is_uri(ref):
        if Path(local_dir).resolve() != Path(ref).resolve():
            raise StorageError(f"publish {local_dir} -> {ref}: a local folder is committed in place")
        return ref
    fs, dest = filesystem(ref)
    src = Path(local_dir)
    tail = []
    for f in sorted(p for p in src.rglob("*") if p.is_file()):
        rel = f.relative_to(src).as_posix()
        if rel == last:
            tail.append((f, rel))
            continue
        _upload(f, fs, f"{dest}/{rel}")
    for f, rel in tail:
        _upload(f, fs, f"{dest}/{rel}")
    return ref


def copy_tree(src: str, dest: str) -> None:
    """Copy every file under the folder ``src`` to ``dest`` (the same store: a server-side copy)."""
    fs, s = filesystem(src)
    _, d = filesystem(dest)
    for info in fs.get_file_info(pafs.FileSelector(s, recursive=True, allow_not_found=True)):
        if info.type == pafs.FileType.File:
            fs.copy_file(info.path, f"{d}/{info.path[len(s) :].lstrip('/')}")


def move_tree(src: str, dest: str) -> str:
    """Move the folder ``src`` to ``dest`` (the same store; a local folder is renamed, an object store's
    copied server-side, then removed); returns ``dest``."""
    if not is_uri(src):
        Path(dest).parent.mkdir(parents=True, exist_ok=True)
        Path(src).rename(dest)
        return dest
    copy_tree(src, dest)
    delete(src)
    return dest


def _upload(src: Path, fs: pafs.FileSystem, dest: str) -> None:
    with open(src, "rb") as fin, fs.open_output_stream(dest) as fout:
        shutil.copyfileobj(fin, fout, 8 * 2**20)


def cache_dir() -> Path:
    return Path(os.environ.get("ICPRL_CACHE", Path.home() / ".cache" / "icprl"))


def local(ref: str | Path, last: str | None = None) -> Path:
    """A local folder with the contents of ``ref``: the path itself for local storage; for a URI,
    this node's cached copy, downloaded (whole, then renamed into place) on first use. With
    ``last``, a remote folder without that file is refused as incomplete."""
    if not is_uri(ref):
        return Path(ref)
    scheme, rest = str(ref).split("://", 1)
    dest = cache_dir() / scheme / rest
    if dest.is_dir():
        return dest
    fs, path = filesystem(ref)
    if last is not None and fs.get_file_info(f"{path}/{last}").type != pafs.FileType.File:
        raise StorageError(f"{ref}: no {last}; the folder is missing or was not completely written")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.parent / f".tmp-{dest.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        infos = fs.get_file_info(pafs.FileSelector(path, recursive=True))
        for info in infos:
            if info.type != pafs.FileType.File:
                continue
            out = tmp / info.path[len(path) :].lstrip("/")
            out.parent.mkdir(parents=True, exist_ok=True)
            with fs.open_input_stream(info.path) as fin, open(out, "wb") as fout:
                shutil.copyfileobj(fin, fout, 8 * 2**20)
        tmp.mkdir(parents=True, exist_ok=True)
        try:
            os.rename(tmp, dest)
        except OSError:  # another process of this node finished the same download first
            if not dest.is_dir():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dest


def torch_load(ref: str | Path, **kwargs: Any) -> Any:
    """``torch.load`` of a file ref (a checkpoint), read straight from storage."""
    if not is_uri(ref):
        return torch.load(ref, **kwargs)
    return torch.load(_io.BytesIO(read_bytes(ref)), **kwargs)
