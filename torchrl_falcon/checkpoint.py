"""Atomic, self-checking training checkpoints.

:func:`save_checkpoint` writes a dict with ``torch.save`` to a temporary file in the target's
directory, fsyncs it and renames it over the target (``os.replace``, atomic on POSIX and
Windows), so a crash mid-write never leaves a half-written checkpoint under the real name.
Before the rename the current checkpoint is kept as ``<name>.prev``, so the last good state
survives even if the newest file is later damaged.

Every file carries a ``kind`` marker, a ``format_version`` and (format 2) a ``digest``: the
SHA-256 of a canonical encoding of everything else in the file (every key, number, string and
every tensor's dtype, shape and bytes). :func:`load_checkpoint` checks them and raises
:class:`CheckpointError` with the file, what looks wrong (empty, truncated, not a checkpoint,
corrupt, altered content, missing keys, newer format) and what to do about it. The digest is
what catches silent damage: most flipped bytes of a torch.save archive land in tensor data
(network weights, env tables, RNG states), which unpickle without error; any change of the
loaded content changes the digest. (Format-1 files, written before the digest, still load,
unverified.) A digest detects damage, not a deliberate forgery (anyone can recompute it).

Loading uses ``torch.load(weights_only=True)``: a checkpoint can never run code on load.
What a checkpoint may hold is checked when *saving* (so a run does not discover an unloadable
checkpoint only when resuming): ``dict``/``OrderedDict`` (plain keys), ``list``, ``tuple``,
``None``, ``bool``, ``int`` (any size), ``float``, ``str``, tensors (``torch.get_rng_state()``,
``torch.Generator.get_state()``), ``torch.dtype``/``torch.device``/``torch.Size``, and numpy
arrays and scalars (``np.random.get_state()``), which are stored as byte tensors and restored
exactly (dtype and shape). ``random.getstate()`` is plain tuples and ints, so it round-trips as
is. Convert anything else (dataclasses: :func:`torchrl_falcon.config.to_dict`; paths: ``str``).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pickle
import shutil
import tempfile
import time
import zipfile
from collections import OrderedDict
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "DIGEST_KEY",
    "FORMAT_VERSION",
    "KIND",
    "PREV_SUFFIX",
    "CheckpointError",
    "content_digest",
    "latest_checkpoint",
    "load_checkpoint",
    "previous_path",
    "save_checkpoint",
]

#: Value of the ``kind`` marker written into every checkpoint.
KIND = "torchrl_falcon.checkpoint"
#: Current on-disk format; files with a larger version are refused with a clear message.
FORMAT_VERSION = 2
#: Name of the digest entry of a format-2 file.
DIGEST_KEY = "digest"
#: Suffix of the kept previous checkpoint (``checkpoint.pt`` -> ``checkpoint.pt.prev``).
PREV_SUFFIX = ".prev"

_NDARRAY_TAG = "__torchrl_falcon_ndarray__"
_ZIP_MAGIC = b"PK\x03\x04"
_PLAIN_LEAVES = (type(None), bool, int, float, str, torch.dtype, torch.device, torch.Size)


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: the message names the file, the problem and the fix."""


def previous_path(path: str | os.PathLike[str]) -> Path:
    """Where :func:`save_checkpoint` keeps the previous good checkpoint for ``path``."""
    path = Path(path)
    return path.with_name(path.name + PREV_SUFFIX)


# --------------------------------------------------------------------------------------------
# Encoding for weights_only loading
# --------------------------------------------------------------------------------------------


def _encode(value: Any, key: str) -> Any:
    if isinstance(value, torch.Tensor) or type(value) in _PLAIN_LEAVES:
        return value
    if type(value) in (dict, OrderedDict):
        out = type(value)()
        for k, v in value.items():
            if type(k) not in (str, int, float, bool, type(None)):
                raise TypeError(
                    f"checkpoint key {k!r} under {key or '<root>'!r} has type "
                    f"{type(k).__name__}; use str or int keys"
                )
            out[k] = _encode(v, f"{key}.{k}" if key else str(k))
        return out
    if type(value) in (list, tuple):
        return type(value)(_encode(v, f"{key}[{i}]") for i, v in enumerate(value))
    if isinstance(value, (np.ndarray, np.generic)):
        arr = np.asarray(value)
        if arr.dtype.hasobject:
            raise TypeError(
                f"checkpoint value {key!r}: numpy arrays of dtype object are not supported"
            )
        data = torch.frombuffer(bytearray(np.ascontiguousarray(arr).tobytes()), dtype=torch.uint8)
        return {
            _NDARRAY_TAG: data,
            "dtype": arr.dtype.str,
            "shape": list(arr.shape),
            "scalar": isinstance(value, np.generic),
        }
    raise TypeError(
        f"checkpoint value {key or '<root>'!r} has type {type(value).__module__}."
        f"{type(value).__qualname__}, which torch.load(weights_only=True) cannot read back; "
        "store plain containers, numbers, strings, tensors or numpy arrays instead "
        "(e.g. dataclasses via torchrl_falcon.config.to_dict, paths as str)"
    )


def _decode(value: Any) -> Any:
    if type(value) in (dict, OrderedDict):
        if _NDARRAY_TAG in value:
            raw = value[_NDARRAY_TAG].numpy().tobytes()
            arr = np.frombuffer(raw, dtype=np.dtype(value["dtype"])).reshape(value["shape"]).copy()
            return arr[()] if value.get("scalar") else arr
        out = type(value)()
        for k, v in value.items():
            out[k] = _decode(v)
        return out
    if type(value) in (list, tuple):
        return type(value)(_decode(v) for v in value)
    return value


# --------------------------------------------------------------------------------------------
# Digest
# --------------------------------------------------------------------------------------------


def content_digest(obj: Any) -> str:
    """SHA-256 (hex) of a canonical encoding of ``obj`` (what :func:`save_checkpoint` stores).

    Types are tagged and lengths prefixed, so different structures never encode alike; dict
    order counts (it is what the file holds); tensors contribute dtype, shape and their bytes
    (on the CPU, contiguous), so the digest is the same whatever ``map_location`` was.
    """
    h = hashlib.sha256()
    _feed(h, obj)
    return h.hexdigest()


def _feed(h: Any, v: Any) -> None:
    t = type(v)
    if t in (dict, OrderedDict):
        h.update(b"D%d:" % len(v))
        for k, x in v.items():
            _feed(h, k)
            _feed(h, x)
    elif t in (list, tuple):
        h.update(b"L%d:" % len(v) if t is list else b"T%d:" % len(v))
        for x in v:
            _feed(h, x)
    elif v is None:
        h.update(b"N")
    elif t is bool:
        h.update(b"B1" if v else b"B0")
    elif t is int:
        h.update(b"I%d;" % v)
    elif t is float:
        h.update(b"F" + float.hex(v).encode() + b";")
    elif t is str:
        raw = v.encode("utf-8", "surrogatepass")
        h.update(b"S%d:" % len(raw) + raw)
    elif isinstance(v, torch.Tensor):
        x = v.detach()
        if x.layout != torch.strided:
            x = x.to_dense()
        x = x.to("cpu").contiguous()
        h.update(f"X{x.dtype}{tuple(x.shape)}:".encode())
        if x.numel():
            h.update(x.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif t in (torch.dtype, torch.device, torch.Size):
        h.update(f"{t.__name__}({v});".encode())
    else:  # what _encode lets through is covered above; be explicit rather than guess
        raise TypeError(f"content_digest: unsupported type {t.__name__}")


# --------------------------------------------------------------------------------------------
# Saving
# --------------------------------------------------------------------------------------------


def _looks_complete(path: Path) -> bool:
    """Cheap check that a file is a whole torch.save zip archive (no unpickling)."""
    try:
        if not (path.is_file() and path.stat().st_size > 0 and zipfile.is_zipfile(path)):
            return False
        with zipfile.ZipFile(path) as z:
            return any(name.endswith("/data.pkl") for name in z.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def _fsync_dir(directory: Path) -> None:
    with contextlib.suppress(OSError, AttributeError):  # not possible on every platform
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _keep_previous(path: Path) -> None:
    """Make ``<path>.prev`` a copy of ``path`` without ever leaving ``path`` missing."""
    prev = previous_path(path)
    tmp = path.with_name(f".{prev.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(path, tmp)  # a second name for the current file: instant, no copy
    except OSError:
        shutil.copy2(path, tmp)
    os.replace(tmp, prev)


def save_checkpoint(
    obj: Mapping[str, Any], path: str | os.PathLike[str], *, keep_previous: bool = True
) -> Path:
    """Atomically write ``obj`` to ``path``; keep the current file as ``<path>.prev`` first.

    Raises ``TypeError`` (before touching any file) if ``obj`` holds something that
    :func:`load_checkpoint` could not read back. A current file that is itself damaged is not
    rotated into ``.prev``, so an older good ``.prev`` is never overwritten by a broken file.
    Returns the path written.
    """
    if not isinstance(obj, Mapping):
        raise TypeError(f"save_checkpoint expects a dict, got {type(obj).__name__}")
    path = Path(path)
    record = {
        "kind": KIND,
        "format_version": FORMAT_VERSION,
        "torch_version": str(torch.__version__),  # TorchVersion is not weights_only-safe
        "saved_at_unix": time.time(),
        "payload": _encode(dict(obj), ""),
    }
    record[DIGEST_KEY] = content_digest(record)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(record, f)
            f.flush()
            os.fsync(f.fileno())
        if keep_previous and _looks_complete(path):
            _keep_previous(path)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


class _Problem(Exception):
    """Internal: what is wrong with one file (the caller adds the file name and the fix)."""

    def __init__(self, problem: str) -> None:
        super().__init__(problem)
        self.problem = problem


def _fix_hint(path: Path, required_keys: list[str]) -> str:
    if path.name.endswith(PREV_SUFFIX):
        return (
            "this is already the kept previous checkpoint; no older one exists, "
            "so start the run again without --resume"
        )
    prev = previous_path(path)
    if not prev.exists():
        return f"no previous checkpoint ({prev.name}) exists; start the run again without --resume"
    try:
        _load(prev, "cpu", required_keys)
    except (_Problem, CheckpointError) as exc:
        problem = exc.problem if isinstance(exc, _Problem) else str(exc)
        return (
            f"the previous checkpoint {prev} cannot be used either (it {problem}); "
            "start the run again without --resume"
        )
    return (
        f"the previous good checkpoint is kept at {prev}; to resume from it, copy it over "
        f"the broken file (cp '{prev}' '{path}') and run again with --resume"
    )


def load_checkpoint(
    path: str | os.PathLike[str],
    map_location: Any = None,
    *,
    required_keys: Iterable[str] = (),
) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` and return the saved dict.

    Raises :class:`CheckpointError` if the file is missing, empty, truncated, not a checkpoint
    (no ``kind``/``format_version`` marker), of a newer format, corrupt, or lacks any of
    ``required_keys``; the message says whether ``<path>.prev`` is a usable fallback.
    ``map_location`` is passed to ``torch.load``.
    """
    path = Path(path)
    required = list(required_keys)
    try:
        return _load(path, map_location, required)
    except _Problem as exc:
        raise CheckpointError(
            f"checkpoint {path} {exc.problem}; {_fix_hint(path, required)}"
        ) from exc.__cause__


def _load(path: Path, map_location: Any, required_keys: list[str]) -> dict[str, Any]:
    path = Path(path)
    if not path.exists():
        raise _Problem("does not exist")
    if not path.is_file():
        raise _Problem("is not a file")
    size = path.stat().st_size
    if size == 0:
        raise _Problem("is empty (0 bytes): the write was interrupted or the disk is full")
    with path.open("rb") as f:
        head = f.read(4)
    if head != _ZIP_MAGIC:
        raise _Problem(
            f"is not a checkpoint: it does not start like a torch.save zip archive "
            f"(first bytes {head!r})",
        )
    if not zipfile.is_zipfile(path):
        raise _Problem(
            f"is truncated ({size} bytes, the end of the zip archive is missing): the write "
            "was interrupted or the file was cut short",
        )
    # Load on the CPU so the digest can read every byte (a "meta" map_location has none);
    # move to map_location after verifying.
    try:
        record = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise _Problem(
            f"holds objects that a safe load refuses ({_refusal_detail(exc)}); it was not written "
            "by save_checkpoint and may have been crafted to run code: do not load it by other "
            "means",
        ) from exc
    except Exception as exc:  # anything torch.load trips over in a damaged file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise _Problem(f"is corrupt and cannot be read ({type(exc).__name__}: {first})") from exc

    if not isinstance(record, dict) or "kind" not in record or "format_version" not in record:
        what = f"a {type(record).__name__}" if not isinstance(record, dict) else "a dict"
        raise _Problem(
            f"is a torch file but not a torchrl_falcon checkpoint ({what} without the 'kind' and "
            "'format_version' markers; write checkpoints with torchrl_falcon.checkpoint."
            "save_checkpoint)",
        )
    if record["kind"] != KIND:
        raise _Problem(f"has kind {record['kind']!r}, expected {KIND!r}")
    version = record["format_version"]
    if type(version) is not int or version < 1:
        raise _Problem(f"has an invalid format_version {version!r}; expected an int >= 1")
    if version > FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format_version {version}, newer than this torchrl_falcon "
            f"reads (up to {FORMAT_VERSION}); upgrade torchrl_falcon to load it"
        )
    if DIGEST_KEY in record or version >= 2:
        stored = record.get(DIGEST_KEY)
        rest = {k: v for k, v in record.items() if k != DIGEST_KEY}
        try:
            actual = content_digest(rest)
        except TypeError as exc:
            raise _Problem(f"holds content a checkpoint never has ({exc})") from exc
        if type(stored) is not str or stored != actual:
            raise _Problem(
                "does not match its digest: its content was altered after it was written (a "
                "damaged disk or copy, or an edit); nothing from it was used",
            )
    payload = record.get("payload")
    if not isinstance(payload, dict):
        raise _Problem(f"has no payload dict (got {type(payload).__name__})")
    data = _decode(payload)
    if map_location is not None:
        data = _to_location(data, map_location, path)
    missing = [k for k in required_keys if k not in data]
    if missing:
        raise _Problem(
            f"lacks required keys {missing} (it has {sorted(map(str, data))}); it was written by "
            "an incompatible version or a different tool",
        )
    return data


def _to_location(data: Any, map_location: Any, path: Path) -> Any:
    """Apply ``map_location`` after a CPU load: devices by ``Tensor.to``; a dict or a callable
    as torch.load applies it (by loading the verified file once more)."""
    if isinstance(map_location, (str, torch.device)):
        device = torch.device(map_location)
        return data if device.type == "cpu" else _tree_to(data, device)
    record = torch.load(path, map_location=map_location, weights_only=True)
    return _decode(record["payload"])


def _tree_to(v: Any, device: torch.device) -> Any:
    if isinstance(v, torch.Tensor):
        return v.to(device)
    if type(v) in (dict, OrderedDict):
        return type(v)((k, _tree_to(x, device)) for k, x in v.items())
    if type(v) in (list, tuple):
        return type(v)(_tree_to(x, device) for x in v)
    return v


def _refusal_detail(exc: BaseException) -> str:
    """What PyTorch's weights_only refusal says is wrong, without its advice to load unsafely.

    PyTorch's message suggests re-running with ``weights_only=False`` or allow-listing the
    global: both would run whatever the file asks for, so only the diagnosis is kept.
    """
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    diagnosis = [ln for ln in lines if ln.startswith(("WeightsUnpickler error", "Trying to load", "Unsupported"))]
    keep = []
    for ln in diagnosis:
        ln = ln.removeprefix("WeightsUnpickler error:").strip()
        # drop every sentence that tells how to get around the check
        sentences = [
            x for x in ln.split(". ") if not any(w in x for w in ("weights_only", "safe_globals", "Please use"))
        ]
        if sentences:
            keep.append(". ".join(sentences).rstrip("."))
    return keep[0] if keep else type(exc).__name__


def latest_checkpoint(run_dir: str | os.PathLike[str], pattern: str = "*.pt") -> Path | None:
    """The most recently written checkpoint under ``run_dir`` (recursive), or ``None``.

    Kept ``.prev`` files and hidden temporary files are ignored; ties in modification time are
    broken by name.
    """
    root = Path(run_dir)
    if not root.is_dir():
        return None
    found = [
        p
        for p in root.rglob(pattern)
        if p.is_file() and not p.name.startswith(".") and not p.name.endswith(PREV_SUFFIX)
    ]
    if not found:
        return None
    return max(found, key=lambda p: (p.stat().st_mtime_ns, p.name))
