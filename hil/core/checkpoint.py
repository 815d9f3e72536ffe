"""Crash-safe checkpoints of what a learning controller has learned.

A checkpoint holds a nested *payload*: dicts with ``str`` keys whose leaves are

* numpy arrays of any shape (including 0-d) and any dtype that holds no Python objects,
* numpy scalars (``np.float32(1.5)``, ``np.int64(3)``; restored as the same numpy scalar type),
* Python ``int``, ``float``, ``bool``, ``str`` and ``None`` (exact types, not subclasses),
* lists of those Python scalars.

File format
-----------
One file per checkpoint, ``{prefix}-{sequence:08d}.ckpt`` in the store's directory::

    HILCKPT1\\n
    sha256=<64 hex digits> length=<body bytes> created_s=<float repr>\\n
    <body>

The SHA-256 digest and length cover the body. The body is an uncompressed ZIP archive (the layout
of an ``.npz`` file) holding ``structure.json`` -- the dict nesting, the scalars and one reference
per array -- and one ``.npy`` member per array. Nothing is ever pickled: arrays are written and read
with ``allow_pickle=False``, so a file holding an object array is refused on load.

Writes are atomic: the file is written as ``.{prefix}-{sequence:08d}-<random>.tmp`` in the same
directory, fsynced, renamed onto its final name with :func:`os.replace`, and the directory is
fsynced. A crash at any point leaves the previous set of checkpoints, or that set plus the new one,
complete; a leftover temp file is ignored by :meth:`CheckpointStore.list` and
:meth:`CheckpointStore.load_latest` and removed by the next :meth:`CheckpointStore.save`.

The store assumes one writer per ``(directory, prefix)``: two processes saving concurrently could
pick the same sequence number.
"""

from __future__ import annotations

import builtins
import contextlib
import hashlib
import io
import json
import logging
import math
import os
import re
import secrets
import struct
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.common.errors import CheckpointError, CorruptCheckpointError

__all__ = ["CheckpointInfo", "CheckpointStore"]

_log = logging.getLogger("hil.core.checkpoint")

MAGIC = b"HILCKPT1\n"
# The header line is short; bounding the search keeps a garbage file from making us scan it whole.
_MAX_HEADER_LEN = 256
MAX_BODY_BYTES = 256 * 1024 * 1024
"""Largest checkpoint body loaded, bytes (the learners' states are kilobytes to megabytes)."""
_HEADER_RE = re.compile(
    rb"sha256=(?P<digest>[0-9a-f]{64}) length=(?P<length>[0-9]{1,20}) created_s=(?P<created>[^\s]{1,40})\n"
)
_FORMAT_VERSION = 1
_STRUCTURE_MEMBER = "structure.json"
_ARRAY_REF_RE = re.compile(r"a[0-9]{1,12}", re.ASCII)
# Every entry gets the same timestamp so that equal payloads give byte-identical bodies.
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
_PREFIX_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", re.ASCII)


@dataclass(frozen=True)
class CheckpointInfo:
    """Where a checkpoint lives and when it was taken.

    Attributes:
        path: the checkpoint file.
        sequence: the number in the file name; larger is newer.
        created_s: the caller's timestamp in seconds (the control loop's clock) passed to
            :meth:`CheckpointStore.save`. :meth:`CheckpointStore.list` reports ``nan`` for a file
            whose header cannot be read.
    """

    path: Path
    sequence: int
    created_s: float


class CheckpointStore:
    """Numbered checkpoint files of one prefix in one directory, keeping the newest ``keep``.

    Args:
        directory: where checkpoints live; created with its parents by the first :meth:`save`.
        keep: how many checkpoints :meth:`save` keeps (newest first); must be >= 1.
        prefix: file name prefix, letters/digits/``_.-``, not starting with ``.`` or ``-``.
        on_corrupt: called with a :class:`CorruptCheckpointError` for every unusable file that
            :meth:`load_latest` skips; when ``None`` the error is logged as a warning on the
            ``hil.core.checkpoint`` logger. An exception raised by the callback propagates.

    Raises:
        TypeError: ``keep`` is not an int.
        ValueError: ``keep`` < 1, or ``prefix`` is not a plain file name prefix.
    """

    def __init__(
        self,
        directory: Path,
        keep: int = 3,
        prefix: str = "ckpt",
        on_corrupt: Callable[[CorruptCheckpointError], None] | None = None,
    ) -> None:
        if isinstance(keep, bool) or not isinstance(keep, int):
            raise TypeError(f"keep must be an int, got {keep!r}")
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        if not isinstance(prefix, str) or not _PREFIX_RE.fullmatch(prefix):
            raise ValueError(f"prefix must match {_PREFIX_RE.pattern!r}, got {prefix!r}")
        self.directory = Path(directory)
        self.keep = keep
        self.prefix = prefix
        self.on_corrupt = on_corrupt
        self._final_re = re.compile(re.escape(prefix) + r"-([0-9]{8,})\.ckpt", re.ASCII)
        self._temp_re = re.compile(r"\." + re.escape(prefix) + r"-[0-9]{8,}-[0-9a-f]+\.tmp", re.ASCII)
        # Files that load_latest found corrupt. save() neither prunes them nor counts them towards
        # `keep`, so a file a human may want to inspect survives this process's later saves.
        self._corrupt: set[Path] = set()

    # ------------------------------------------------------------------ public API

    def save(self, payload: Mapping[str, Any], created_s: float) -> CheckpointInfo:
        """Write ``payload`` as the next checkpoint, then prune to the newest ``keep``.

        Args:
            payload: the nested mapping described in the module docstring.
            created_s: the caller's timestamp in seconds (e.g. the control loop's clock); must be
                finite. Stored in the header, not interpreted.

        Returns:
            The info of the checkpoint just written.

        Raises:
            CheckpointError: a leaf or key is unsupported (the message names the key path), or the
                write failed (the message carries the OS error). On a failed write no older
                checkpoint is removed and the temp file and any new final file are removed (best
                effort: a removal that itself fails leaves a complete, valid file).
            ValueError: ``created_s`` is not a finite number.
        """
        created = _check_created(created_s)
        # Encode before touching the disk, so an unsupported payload changes nothing.
        body = _encode_body(payload, created)
        header = (
            f"sha256={hashlib.sha256(body).hexdigest()} length={len(body)} created_s={created!r}\n"
        ).encode("ascii")
        data = MAGIC + header + body

        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CheckpointError(f"{self.directory}: cannot create checkpoint directory: {exc}") from exc
        self._remove_stale_temps()
        existing = self._scan()
        sequence = existing[-1][0] + 1 if existing else 1
        final = self.directory / f"{self.prefix}-{sequence:08d}.ckpt"
        self._write_atomically(final, sequence, data)

        info = CheckpointInfo(path=final, sequence=sequence, created_s=created)
        self._prune()
        return info

    def load_latest(
        self, validate: Callable[[dict[str, Any]], None] | None = None
    ) -> tuple[dict[str, Any], CheckpointInfo] | None:
        """Load the newest usable checkpoint.

        ``validate`` checks a decoded payload's content (finite values, the sections and shapes its
        user expects) and raises ``ValueError`` for one it cannot use: that file is corrupt like
        one with a bad checksum, and the next older one is tried.

        Files are tried newest first. A file with a bad magic line or header, a truncated or
        over-long body, a checksum mismatch, or a body that cannot be decoded (including one that
        would need pickle) is reported as a :class:`CorruptCheckpointError` through ``on_corrupt``
        (or a warning on the ``hil.core.checkpoint`` logger) and skipped; it is never deleted.

        Returns:
            ``(payload, info)`` of the newest usable checkpoint, or ``None`` when there is none.

        Raises:
            CheckpointError: the directory or a checkpoint file cannot be read for a reason other
                than its content (e.g. permissions); falling back to an older checkpoint then would
                silently lose learning that may well be intact.
        """
        for sequence, path in reversed(self._scan()):
            try:
                data = _read_capped(path)
            except FileNotFoundError:
                continue  # removed between listing and reading: not a checkpoint any more
            except _Corrupt as exc:
                self._corrupt.add(path)
                self._report(CorruptCheckpointError(path, str(exc)))
                continue
            except OSError as exc:
                raise CheckpointError(f"{path}: cannot read checkpoint: {exc}") from exc
            try:
                created, body = _unframe(data)
                payload = _decode_body(body, created)
                if validate is not None:
                    try:
                        validate(payload)
                    except ValueError as exc:
                        raise _Corrupt(f"content: {exc}") from None
            except _Corrupt as exc:
                self._corrupt.add(path)
                self._report(CorruptCheckpointError(path, str(exc)))
                continue
            self._corrupt.discard(path)
            return payload, CheckpointInfo(path=path, sequence=sequence, created_s=created)
        return None

    def list(self) -> builtins.list[CheckpointInfo]:
        """The checkpoint files of this prefix, oldest first, newest last.

        Only file names are checked, not content; ``created_s`` is read from each file's header
        and is ``nan`` when that header cannot be read or parsed. Temp files are never listed.
        A missing directory gives an empty list.

        Raises:
            CheckpointError: the directory exists but cannot be listed.
        """
        return [
            CheckpointInfo(path=path, sequence=seq, created_s=_peek_created(path))
            for seq, path in self._scan()
        ]

    def clear(self) -> int:
        """Remove every checkpoint of this prefix, corrupt ones included, and leftover temp files.

        Meant for a deliberate fresh start (``--fresh``).

        Returns:
            The number of checkpoint files removed (temp files are not counted).

        Raises:
            CheckpointError: a file could not be removed or the directory could not be listed.
        """
        self._remove_stale_temps(strict=True)
        removed = 0
        for _, path in self._scan():
            try:
                path.unlink()
            except FileNotFoundError:
                continue
            except OSError as exc:
                raise CheckpointError(f"{path}: cannot remove checkpoint: {exc}") from exc
            removed += 1
        self._corrupt.clear()
        return removed

    # ------------------------------------------------------------------ internals

    def _scan(self) -> builtins.list[tuple[int, Path]]:
        """``(sequence, path)`` of every checkpoint file name of this prefix, ascending."""
        found: builtins.list[tuple[int, Path]] = []
        try:
            with os.scandir(self.directory) as entries:
                for entry in entries:
                    m = self._final_re.fullmatch(entry.name)
                    if m is None:
                        continue
                    seq = int(m.group(1))
                    # ckpt-000000001.ckpt would parse as 1 too; only the canonical spelling counts.
                    if entry.name != f"{self.prefix}-{seq:08d}.ckpt" or not entry.is_file():
                        continue
                    found.append((seq, Path(entry.path)))
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise CheckpointError(f"{self.directory}: cannot list checkpoints: {exc}") from exc
        found.sort()
        return found

    def _write_atomically(self, final: Path, sequence: int, data: bytes) -> None:
        """Write ``data`` to ``final`` via a fsynced temp file; raise CheckpointError on failure."""
        temp = self.directory / f".{self.prefix}-{sequence:08d}-{secrets.token_hex(8)}.tmp"
        replaced = False
        try:
            fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o644)
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(temp, final)
            replaced = True
            _fsync_directory(self.directory)
        except BaseException as exc:
            # Undo whatever got on disk, so a failed save leaves exactly the previous set of files.
            # After os.replace that means removing the (complete) new file: the caller was told the
            # save failed, and it must not turn up on the next load.
            with contextlib.suppress(OSError):
                (final if replaced else temp).unlink()
            if isinstance(exc, OSError):
                raise CheckpointError(f"{final}: cannot write checkpoint: {exc}") from exc
            raise

    def _prune(self) -> None:
        """Remove all but the newest ``keep`` usable-looking checkpoints; never raises."""
        candidates = [path for _, path in self._scan_quietly() if path not in self._corrupt]
        for path in candidates[: max(0, len(candidates) - self.keep)]:
            try:
                path.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:
                # The new checkpoint is already safe; a leftover old file only costs disk space.
                _log.warning("%s: cannot remove old checkpoint: %s", path, exc)

    def _scan_quietly(self) -> builtins.list[tuple[int, Path]]:
        try:
            return self._scan()
        except CheckpointError as exc:
            _log.warning("%s", exc)
            return []

    def _remove_stale_temps(self, strict: bool = False) -> None:
        """Delete temp files left by an interrupted save of this prefix."""
        try:
            names = os.listdir(self.directory)
        except FileNotFoundError:
            return
        except OSError as exc:
            if strict:
                raise CheckpointError(f"{self.directory}: cannot list checkpoints: {exc}") from exc
            _log.warning("%s: cannot list checkpoint directory: %s", self.directory, exc)
            return
        for name in names:
            if not self._temp_re.fullmatch(name):
                continue
            try:
                (self.directory / name).unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:
                if strict:
                    raise CheckpointError(f"{self.directory / name}: cannot remove temp file: {exc}") from exc
                # A stale temp file is harmless (never listed); do not fail the save over it.
                _log.warning("%s: cannot remove stale temp file: %s", self.directory / name, exc)

    def _report(self, err: CorruptCheckpointError) -> None:
        if self.on_corrupt is not None:
            self.on_corrupt(err)
        else:
            _log.warning("%s", err)


# ---------------------------------------------------------------------- file framing


class _Corrupt(Exception):
    """Why a file is unusable; load_latest turns it into a CorruptCheckpointError with the path."""


def _check_created(created_s: float) -> float:
    if isinstance(created_s, bool) or not isinstance(created_s, int | float | np.integer | np.floating):
        raise ValueError(f"created_s must be a number of seconds, got {created_s!r}")
    created = float(created_s)
    if not math.isfinite(created):
        # nan is what list() reports for an unreadable header; keep the two distinguishable.
        raise ValueError(f"created_s must be finite, got {created!r}")
    return created


def _fsync_directory(directory: Path) -> None:
    """Make the rename durable. Raises OSError."""
    if os.name == "nt":  # pragma: no cover - directories cannot be opened for fsync on Windows
        return
    fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _parse_header(data: bytes) -> tuple[str, int, float, int]:
    """Return ``(digest, body length, created_s, body offset)``; raise _Corrupt."""
    if len(data) < len(MAGIC):
        if MAGIC.startswith(data):
            raise _Corrupt(f"truncated: {len(data)} bytes, shorter than the magic line")
        raise _Corrupt("bad magic line")
    if not data.startswith(MAGIC):
        raise _Corrupt("bad magic line")
    end = data.find(b"\n", len(MAGIC), len(MAGIC) + _MAX_HEADER_LEN)
    if end < 0:
        if len(data) < len(MAGIC) + _MAX_HEADER_LEN:
            raise _Corrupt("truncated: header line incomplete")
        raise _Corrupt("bad header: no end of line")
    m = _HEADER_RE.fullmatch(data, len(MAGIC), end + 1)
    if m is None:
        raise _Corrupt("bad header line")
    try:
        created = float(m.group("created").decode("ascii"))
    except ValueError:
        raise _Corrupt("bad header: created_s is not a number") from None
    if not math.isfinite(created):
        raise _Corrupt("bad header: created_s is not finite")
    return m.group("digest").decode("ascii"), int(m.group("length")), created, end + 1


def _read_capped(path: Path) -> bytes:
    """The whole file, read only after its header says a body of at most :data:`MAX_BODY_BYTES`
    and the file's size matches it (a huge or padded file is refused before it is read).

    Raises:
        _Corrupt: bad header, a body over the cap, or a size that does not match the header.
        OSError: the file cannot be read.
    """
    with path.open("rb") as fh:
        head = fh.read(len(MAGIC) + _MAX_HEADER_LEN)
        if not head.startswith(MAGIC) or b"\n" not in head[len(MAGIC) :]:
            return head  # too short or not a checkpoint: _unframe says which
        _, length, _, offset = _parse_header(head)
        if length > MAX_BODY_BYTES:
            raise _Corrupt(f"header says a {length}-byte body, more than the {MAX_BODY_BYTES}-byte cap")
        found = os.fstat(fh.fileno()).st_size - offset
        if found < length:
            raise _Corrupt(f"truncated: header says {length} body bytes, found {found}")
        if found > length:
            raise _Corrupt(f"{found - length} unexpected bytes after the body")
        fh.seek(0)
        return fh.read(offset + length + 1)


def _unframe(data: bytes) -> tuple[float, bytes]:
    """Check magic, header, length and checksum; return ``(created_s, body)``.

    Raises _Corrupt.
    """
    digest, length, created, offset = _parse_header(data)
    body = data[offset:]
    if len(body) < length:
        raise _Corrupt(f"truncated: header says {length} body bytes, found {len(body)}")
    if len(body) > length:
        raise _Corrupt(f"{len(body) - length} unexpected bytes after the body")
    if hashlib.sha256(body).hexdigest() != digest:
        raise _Corrupt("SHA-256 of the body does not match the header")
    return created, body


def _peek_created(path: Path) -> float:
    """``created_s`` from a file's header, or nan when it cannot be read; never raises."""
    try:
        with path.open("rb") as fh:
            head = fh.read(len(MAGIC) + _MAX_HEADER_LEN)
        return _parse_header(head)[2]
    except (OSError, _Corrupt):
        return math.nan


# ---------------------------------------------------------------------- body encoding


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _float_bits(value: float) -> str:
    # The raw IEEE-754 bits keep every float exact, including -0.0 and NaN sign and payload.
    return struct.pack("<d", value).hex()


def _bits_float(bits: object, where: str) -> float:
    if not isinstance(bits, str) or len(bits) != 16:
        raise _Corrupt(f"{where}: bad float encoding")
    try:
        return float(struct.unpack("<d", bytes.fromhex(bits))[0])
    except ValueError:
        raise _Corrupt(f"{where}: bad float encoding") from None


def _encode_scalar(value: object) -> dict[str, Any] | None:
    """JSON node of a Python scalar, or None if ``value`` is not one of the supported scalars."""
    # Exact type checks: bool is an int subclass, and subclasses such as IntEnum would not come
    # back as the same type.
    if value is None:
        return {"t": "none"}
    if type(value) is bool:
        return {"t": "bool", "v": value}
    if type(value) is int:
        return {"t": "int", "v": value}
    if type(value) is float:
        return {"t": "float", "v": _float_bits(value)}
    if type(value) is str:
        return {"t": "str", "v": value}
    return None


class _Encoder:
    def __init__(self) -> None:
        self.arrays: dict[str, np.ndarray] = {}
        self._active: set[int] = set()

    def _add_array(self, array: np.ndarray) -> str:
        ref = f"a{len(self.arrays)}"
        self.arrays[ref] = array
        return ref

    def node(self, value: object, where: str) -> dict[str, Any]:
        if isinstance(value, Mapping):
            if id(value) in self._active:
                raise CheckpointError(f"checkpoint payload: {where or '<root>'}: contains itself")
            self._active.add(id(value))
            try:
                items: dict[str, Any] = {}
                for key, sub in value.items():
                    if type(key) is not str:
                        raise CheckpointError(
                            f"checkpoint payload: {_join(where, repr(key))}: keys must be str, "
                            f"got {type(key).__name__}"
                        )
                    items[key] = self.node(sub, _join(where, key))
            finally:
                self._active.discard(id(value))
            return {"t": "dict", "v": items}
        if isinstance(value, np.ndarray):
            # memmap is fine (np.asarray gives the plain array); other subclasses (masked arrays,
            # matrix) carry state an ndarray would silently drop.
            if type(value) is not np.ndarray and not isinstance(value, np.memmap):
                raise CheckpointError(
                    f"checkpoint payload: {where}: unsupported array subclass {type(value).__name__}"
                )
            if value.dtype.hasobject:
                raise CheckpointError(
                    f"checkpoint payload: {where}: arrays of dtype {value.dtype} would need pickle"
                )
            return {"t": "array", "ref": self._add_array(np.asarray(value))}
        if isinstance(value, np.generic):
            if value.dtype.hasobject:
                raise CheckpointError(f"checkpoint payload: {where}: numpy object scalars would need pickle")
            return {"t": "npscalar", "ref": self._add_array(np.asarray(value))}
        scalar = _encode_scalar(value)
        if scalar is not None:
            return scalar
        if type(value) is list:
            elements = []
            for i, element in enumerate(value):
                enc = _encode_scalar(element)
                if enc is None:
                    raise CheckpointError(
                        f"checkpoint payload: {where}[{i}]: list elements must be int, float, bool, "
                        f"str or None, got {type(element).__name__}"
                    )
                elements.append(enc)
            return {"t": "list", "v": elements}
        raise CheckpointError(
            f"checkpoint payload: {where or '<root>'}: unsupported type {type(value).__name__}"
        )


def _encode_body(payload: Mapping[str, Any], created: float) -> bytes:
    """Encode ``payload``; raise CheckpointError naming the key path of an unsupported value."""
    if not isinstance(payload, Mapping):
        raise CheckpointError(f"checkpoint payload must be a mapping, got {type(payload).__name__}")
    encoder = _Encoder()
    root = encoder.node(payload, "")
    structure = {"format": _FORMAT_VERSION, "created_s": _float_bits(created), "root": root}
    try:
        # ensure_ascii keeps lone surrogates in str values encodable; they round-trip as escapes.
        structure_bytes = json.dumps(structure, ensure_ascii=True, allow_nan=False).encode("ascii")
    except ValueError as exc:  # e.g. an int too large for int->str conversion
        raise CheckpointError(f"checkpoint payload cannot be encoded: {exc}") from exc

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        zf.writestr(zipfile.ZipInfo(_STRUCTURE_MEMBER, date_time=_ZIP_EPOCH), structure_bytes)
        for ref, array in encoder.arrays.items():
            info = zipfile.ZipInfo(f"{ref}.npy", date_time=_ZIP_EPOCH)
            with zf.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, array, allow_pickle=False)
    return buf.getvalue()


class _Decoder:
    def __init__(self, zf: zipfile.ZipFile, refs: set[str]) -> None:
        self._zf = zf
        self._refs = refs
        self.used: set[str] = set()

    def _array(self, ref: object, where: str) -> np.ndarray:
        if not isinstance(ref, str) or ref not in self._refs:
            raise _Corrupt(f"{where}: reference to a missing array")
        if ref in self.used:
            raise _Corrupt(f"{where}: array referenced twice")
        self.used.add(ref)
        with self._zf.open(f"{ref}.npy") as member:
            # allow_pickle=False is the whole point: an object array raises ValueError here.
            array = np.lib.format.read_array(member, allow_pickle=False)
        if array.dtype.hasobject:  # defence in depth; read_array already refuses these
            raise _Corrupt(f"{where}: object array refused")
        return array

    def node(self, node: object, where: str) -> Any:
        if not isinstance(node, dict) or not isinstance(node.get("t"), str):
            raise _Corrupt(f"{where or '<root>'}: malformed structure node")
        kind = node["t"]
        keys = set(node)
        expected = {"none": {"t"}, "array": {"t", "ref"}, "npscalar": {"t", "ref"}}.get(kind, {"t", "v"})
        if keys != expected:
            raise _Corrupt(f"{where or '<root>'}: malformed {kind!r} node")
        value = node.get("v")
        if kind == "dict":
            if not isinstance(value, dict):
                raise _Corrupt(f"{where or '<root>'}: malformed dict node")
            return {key: self.node(sub, _join(where, key)) for key, sub in value.items()}
        if kind == "array":
            return self._array(node["ref"], where)
        if kind == "npscalar":
            array = self._array(node["ref"], where)
            if array.shape != ():
                raise _Corrupt(f"{where}: numpy scalar stored with shape {array.shape}")
            return array[()]
        if kind == "list":
            if not isinstance(value, list):
                raise _Corrupt(f"{where}: malformed list node")
            return [self._scalar(element, f"{where}[{i}]") for i, element in enumerate(value)]
        return self._scalar(node, where)

    def _scalar(self, node: object, where: str) -> Any:
        if not isinstance(node, dict):
            raise _Corrupt(f"{where}: malformed scalar node")
        kind = node.get("t")
        value = node.get("v")
        if kind == "none" and set(node) == {"t"}:
            return None
        if set(node) != {"t", "v"}:
            raise _Corrupt(f"{where}: malformed scalar node")
        if kind == "bool" and type(value) is bool:
            return value
        if kind == "int" and type(value) is int:
            return value
        if kind == "float":
            return _bits_float(value, where)
        if kind == "str" and type(value) is str:
            return value
        raise _Corrupt(f"{where}: malformed {kind!r} node")


def _decode_body(body: bytes, header_created: float) -> dict[str, Any]:
    """Decode a checksum-verified body; raise _Corrupt on any failure."""
    try:
        return _decode_body_unchecked(body, header_created)
    except _Corrupt:
        raise
    except Exception as exc:
        # The body passed its checksum, so anything the ZIP, .npy or JSON readers raise means the
        # file is not a checkpoint we can understand; their failure modes are open-ended
        # (BadZipFile, ValueError for pickled data, KeyError, EOFError, ...).
        raise _Corrupt(f"body cannot be decoded: {type(exc).__name__}: {exc}") from exc


def _decode_body_unchecked(body: bytes, header_created: float) -> dict[str, Any]:
    with zipfile.ZipFile(io.BytesIO(body)) as zf:
        names = zf.namelist()
        if len(names) != len(set(names)):
            raise _Corrupt("duplicate archive members")
        if _STRUCTURE_MEMBER not in names:
            raise _Corrupt(f"no {_STRUCTURE_MEMBER} in the body")
        refs: set[str] = set()
        for name in names:
            if name == _STRUCTURE_MEMBER:
                continue
            ref, dot, ext = name.rpartition(".")
            if dot != "." or ext != "npy" or not _ARRAY_REF_RE.fullmatch(ref):
                raise _Corrupt(f"unexpected archive member {name!r}")
            refs.add(ref)
        structure = json.loads(zf.read(_STRUCTURE_MEMBER).decode("ascii"))
        if not isinstance(structure, dict) or set(structure) != {"format", "created_s", "root"}:
            raise _Corrupt("malformed structure document")
        if structure["format"] != _FORMAT_VERSION:
            raise _Corrupt(f"unknown body format {structure['format']!r}")
        created = _bits_float(structure["created_s"], "created_s")
        # created_s in the header is outside the checksum; the copy in the body vouches for it.
        if created != header_created:
            raise _Corrupt("created_s in the header does not match the body")
        if not isinstance(structure["root"], dict) or structure["root"].get("t") != "dict":
            raise _Corrupt("root of the payload is not a dict")
        decoder = _Decoder(zf, refs)
        payload = decoder.node(structure["root"], "")
        if decoder.used != refs:
            raise _Corrupt(f"{len(refs - decoder.used)} unreferenced arrays in the body")
        return payload


def read_checkpoint(path: Path) -> dict[str, Any]:
    """The payload of one checkpoint file (for tools such as ``hil rules``).

    Raises:
        CheckpointError: if the file cannot be read.
        CorruptCheckpointError: if it fails its checksum or cannot be decoded.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read checkpoint: {exc}") from exc
    try:
        created, body = _unframe(data)
        return _decode_body(body, created)
    except _Corrupt as exc:
        raise CorruptCheckpointError(path, str(exc)) from exc


def first_nonfinite(tree: Any, where: str = "", *, allow_inf: bool = False) -> str | None:
    """The path of the first NaN (or, unless ``allow_inf``, infinite) number in a payload tree,
    None if there is none. Hyperparameters and bounds may rightly be infinite; weights may not."""
    if isinstance(tree, Mapping):
        for key, value in tree.items():
            found = first_nonfinite(value, f"{where}.{key}" if where else str(key), allow_inf=allow_inf)
            if found is not None:
                return found
        return None
    if isinstance(tree, (list, tuple)):
        for i, value in enumerate(tree):
            found = first_nonfinite(value, f"{where}[{i}]", allow_inf=allow_inf)
            if found is not None:
                return found
        return None
    bad = np.isnan if allow_inf else (lambda v: ~np.isfinite(v))
    if isinstance(tree, float | np.floating) and bool(bad(float(tree))):
        return where
    if isinstance(tree, np.ndarray) and tree.dtype.kind in "fc" and bool(np.any(bad(tree))):
        return where
    return None


def layout_mismatch(expected: Any, got: Any, where: str = "") -> str | None:
    """Where ``got`` differs from ``expected`` in its keys, array shapes or leaf kinds (numbers,
    strings, booleans), None when it has the same layout. Values are not compared."""
    here = where or "the payload"
    if isinstance(expected, Mapping):
        if not isinstance(got, Mapping):
            return f"{here}: a table is expected"
        if set(expected) != set(got):
            missing = sorted(set(expected) - set(got))
            extra = sorted(set(got) - set(expected))
            return f"{here}: missing {missing}, unexpected {extra}"
        for key in expected:
            found = layout_mismatch(expected[key], got[key], f"{where}.{key}" if where else str(key))
            if found is not None:
                return found
        return None
    if isinstance(expected, np.ndarray):
        if not isinstance(got, np.ndarray) or got.shape != expected.shape:
            shape = getattr(got, "shape", type(got).__name__)
            return f"{here}: an array of shape {expected.shape} is expected, got {shape}"
        if got.dtype.kind != expected.dtype.kind:
            return f"{here}: dtype {got.dtype} where {expected.dtype} is expected"
        return None
    if isinstance(expected, bool) or isinstance(got, bool):
        return None if type(expected) is type(got) or expected is None or got is None else f"{here}: kind"
    return None
