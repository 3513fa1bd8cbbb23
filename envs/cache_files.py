"""Shared file handling of the on-disk caches (demos, multi-view data): one folder per cache key holding a
``storage/`` TensorDict memory map and a ``metadata.json`` with a column manifest and a checksum.

Both caches are written to a hidden temp folder beside the target and renamed into place, and checked the same
way when opened; errors (:class:`DamagedCacheError`, :class:`MissingCacheFileError`: one line from a recipe) name
the damaged file and say how to rebuild (``hint``). A full disk while writing one removes the temp folder and
says so (:func:`disk_full_error`).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

STORAGE_DIR = "storage"
METADATA_FILE = "metadata.json"


class CacheError(Exception):
    """A cache folder that cannot be used as it is; the message names the file and says how to rebuild. The recipes
    print it as one line (``agents.training.user_errors``)."""


class DamagedCacheError(CacheError, ValueError):
    """A cache file is truncated, garbled (checksum) or unreadable."""


class MissingCacheFileError(CacheError, FileNotFoundError):
    """A file of a cache folder is missing."""


def disk_full_error(err: BaseException, what: str, target: Path) -> OSError | None:
    """For an ``OSError`` of a full disk (or quota) raised while writing the cache ``target``: an ``OSError`` (same
    errno) saying so; None for any other error."""
    if not (isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT)):
        return None
    return OSError(err.errno, f"the disk is full: could not write the {what} {target}; nothing was cached (the "
                              f"partial folder is removed). Free some space or point RL4D_CACHE at a disk with room, "
                              "then run again")


@contextlib.contextmanager
def cache_write(tmp: Path, what: str, target: Path) -> Iterator[None]:
    """Around writing the cache folder ``target`` in ``tmp``: an ``OSError`` of a full disk is re-raised as
    :func:`disk_full_error`'s message, and ``tmp`` is removed at the end either way (a published folder was
    renamed away from it)."""
    try:
        yield
    except OSError as err:
        full = disk_full_error(err, what, target)
        if full is None:
            raise
        raise full from err
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def config_hash(config: dict) -> str:
    """16 hex digits of the SHA-256 of the canonical JSON of ``config`` (a cache key)."""
    blob = json.dumps(config, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def tensors_sha256(tensors: Iterable[torch.Tensor]) -> str:
    """SHA-256 (hex) over the raw bytes of CPU tensors, in order (memory-mapped tensors included, read in place)."""
    h = hashlib.sha256()
    for tensor in tensors:
        h.update(np.ascontiguousarray(tensor.as_subclass(torch.Tensor).numpy()).reshape(-1).view(np.uint8))
    return h.hexdigest()


def _column_name(key: str | tuple[str, ...]) -> str:
    return key if isinstance(key, str) else "/".join(key)


def column_checksums(data: TensorDictBase) -> dict[str, str]:
    """``{column: SHA-256}`` of every leaf of ``data`` (names as in :func:`column_manifest`)."""
    return {_column_name(key): tensors_sha256([tensor])
            for key, tensor in data.items(include_nested=True, leaves_only=True)}


def check_column_checksums(path: Path, data: TensorDictBase, metadata: dict, what: str, hint: str) -> None:
    """Raise ``ValueError`` naming every column of ``data`` whose bytes differ from
    ``metadata["column_checksums"]`` (or that has no recorded checksum)."""
    recorded = metadata["column_checksums"]
    actual = column_checksums(data)
    bad = sorted(k for k in set(actual) | set(recorded) if actual.get(k) != recorded.get(k))
    if bad:
        raise DamagedCacheError(
            f"{what} storage {path / STORAGE_DIR}: column(s) {bad} do not match their checksums in "
            f"{path / METADATA_FILE} (garbled data); {hint}"
        )


def column_manifest(data: TensorDictBase, storage: Path, batch_dims: int) -> dict:
    """``{column: {file, dtype, shape, bytes}}`` of a memory-mapped TensorDict under ``storage``
    (``shape`` without the ``batch_dims`` leading dims; nested keys joined with ``/``)."""
    columns = {}
    for key, tensor in data.items(include_nested=True, leaves_only=True):
        file = Path(tensor.filename)
        name = _column_name(key)
        columns[name] = {
            "file": str(file.relative_to(storage)),
            "dtype": str(tensor.dtype).removeprefix("torch."),
            "shape": list(tensor.shape[batch_dims:]),
            "bytes": file.stat().st_size,
        }
    return columns


def read_metadata(
    path: Path, what: str, hint: str, format_version: int, parse: Callable[[dict], Any]
) -> tuple[dict, Any]:
    """``(metadata, parse(metadata))`` of the cache folder ``path``; a missing, unreadable (``parse`` raising
    ``ValueError``/``KeyError``/``TypeError``) or other-format ``metadata.json`` raises naming the file.
    ``what`` names the cache in messages (``"demo"``), ``hint`` says how to rebuild."""
    meta_file = path / METADATA_FILE
    if not meta_file.is_file():
        raise MissingCacheFileError(f"{what} metadata {meta_file} is missing; {hint}")
    try:
        metadata = json.loads(meta_file.read_text())
        parsed = parse(metadata)
    except (ValueError, KeyError, TypeError) as err:
        raise DamagedCacheError(f"{what} metadata {meta_file} is unreadable ({err}); {hint}") from err
    if metadata.get("format_version") != format_version:
        raise DamagedCacheError(
            f"{meta_file} has format_version {metadata.get('format_version')}, this rl4d reads {format_version};"
            f" {hint}"
        )
    return metadata, parsed


def open_storage(path: Path, columns: dict, what: str, hint: str) -> TensorDictBase:
    """The memory map ``path/storage`` after checking every manifest column's file exists with its size."""
    storage = path / STORAGE_DIR
    for key, col in columns.items():
        file = storage / col["file"]
        if not file.is_file():
            raise MissingCacheFileError(f"{what} column {key!r}: file {file} is missing; {hint}")
        size = file.stat().st_size
        if size != col["bytes"]:
            raise DamagedCacheError(
                f"{what} column {key!r}: file {file} has {size} bytes, expected {col['bytes']} (truncated?); "
                f"{hint}"
            )
    try:
        return TensorDict.load_memmap(storage)
    except Exception as err:
        raise DamagedCacheError(f"{what} storage {storage} cannot be opened ({err}); {hint}") from err


def check_checksums(path: Path, data: TensorDictBase, metadata: dict, what: str, hint: str,
                    legacy_checksum: Callable[[TensorDictBase], str]) -> None:
    """Check ``data`` against its folder's metadata: per column when the folder records column checksums, else the
    one checksum of folders written before them (``legacy_checksum(data)``)."""
    if "column_checksums" in metadata:
        check_column_checksums(path, data, metadata, what, hint)
    else:
        check_checksum(path, legacy_checksum(data), metadata, what, hint)


def check_checksum(path: Path, actual: str, metadata: dict, what: str, hint: str) -> None:
    """Raise ``ValueError`` when ``actual`` differs from the checksum recorded in the metadata."""
    if actual != metadata.get("checksum"):
        raise DamagedCacheError(
            f"{what} storage {path / STORAGE_DIR} does not match the checksum in {path / METADATA_FILE} "
            f"(garbled data); {hint}"
        )


_TEMP_NAME = re.compile(r"^\.tmp-.+?-(\d+)(?:-[0-9a-f]{8})?$")  # .tmp-<name>-<pid>[-<uuid8>]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_dead_temp_folders(parent: Path) -> list[Path]:
    """Remove the hidden ``.tmp-<name>-<pid>...`` folders under ``parent`` whose writer process no longer runs
    (killed mid-write); a live writer's folder is left alone. Returns the removed folders."""
    removed = []
    if Path(parent).is_dir():
        for p in Path(parent).iterdir():
            m = _TEMP_NAME.match(p.name)
            if m and p.is_dir() and not _pid_alive(int(m.group(1))):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
    return removed


def temp_folder_for(target: Path) -> Path:
    """A fresh hidden folder name beside ``target`` to write a new cache entry into."""
    return target.parent / f".tmp-{target.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def publish_folder(tmp: Path, target: Path, metadata: dict, load: Callable[[Path], Any]) -> None:
    """Write ``metadata.json`` into ``tmp`` and rename ``tmp`` to ``target`` (an existing ``target`` is moved aside
    and dropped first). If another process published the same key meanwhile, its folder is kept (``load`` checks
    it). ``tmp`` is left for the caller to remove."""
    (tmp / METADATA_FILE).write_text(json.dumps(metadata, indent=1))
    if target.exists():  # rebuild: move the old folder aside first, then drop it
        old = target.parent / f".old-{target.name}-{uuid.uuid4().hex[:8]}"
        os.rename(target, old)
        shutil.rmtree(old, ignore_errors=True)
    try:
        os.rename(tmp, target)
    except OSError:
        if not target.exists():
            raise
        load(target)  # another process finished the same key first: keep its (valid) data
