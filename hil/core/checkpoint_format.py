"""The checkpoint file format: framing (magic, header with SHA-256, length and creation time) and
the body (an uncompressed ZIP holding ``structure.json`` and one ``.npy`` per array, never pickled).

:mod:`hil.core.checkpoint` describes the format and keeps the store; this module only turns a
payload into bytes and bytes back into a payload, refusing anything malformed with
:class:`Corrupt`.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import struct
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hil.common.errors import CheckpointError, CorruptCheckpointError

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


# ---------------------------------------------------------------------- file framing


class Corrupt(Exception):
    """Why a file is unusable; load_latest turns it into a CorruptCheckpointError with the path."""


def check_created(created_s: float) -> float:
    if isinstance(created_s, bool) or not isinstance(created_s, int | float | np.integer | np.floating):
        raise ValueError(f"created_s must be a number of seconds, got {created_s!r}")
    created = float(created_s)
    if not math.isfinite(created):
        # nan is what list() reports for an unreadable header; keep the two distinguishable.
        raise ValueError(f"created_s must be finite, got {created!r}")
    return created


def fsync_directory(directory: Path) -> None:
    """Make the rename durable. Raises OSError."""
    if os.name == "nt":  # pragma: no cover - directories cannot be opened for fsync on Windows
        return
    fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def parse_header(data: bytes) -> tuple[str, int, float, int]:
    """Return ``(digest, body length, created_s, body offset)``; raise Corrupt."""
    if len(data) < len(MAGIC):
        if MAGIC.startswith(data):
            raise Corrupt(f"truncated: {len(data)} bytes, shorter than the magic line")
        raise Corrupt("bad magic line")
    if not data.startswith(MAGIC):
        raise Corrupt("bad magic line")
    end = data.find(b"\n", len(MAGIC), len(MAGIC) + _MAX_HEADER_LEN)
    if end < 0:
        if len(data) < len(MAGIC) + _MAX_HEADER_LEN:
            raise Corrupt("truncated: header line incomplete")
        raise Corrupt("bad header: no end of line")
    m = _HEADER_RE.fullmatch(data, len(MAGIC), end + 1)
    if m is None:
        raise Corrupt("bad header line")
    try:
        created = float(m.group("created").decode("ascii"))
    except ValueError:
        raise Corrupt("bad header: created_s is not a number") from None
    if not math.isfinite(created):
        raise Corrupt("bad header: created_s is not finite")
    return m.group("digest").decode("ascii"), int(m.group("length")), created, end + 1


def read_capped(path: Path) -> bytes:
    """The whole file, read only after its header says a body of at most :data:`MAX_BODY_BYTES`
    and the file's size matches it (a huge or padded file is refused before it is read).

    Raises:
        Corrupt: bad header, a body over the cap, or a size that does not match the header.
        OSError: the file cannot be read.
    """
    with path.open("rb") as fh:
        head = fh.read(len(MAGIC) + _MAX_HEADER_LEN)
        if not head.startswith(MAGIC) or b"\n" not in head[len(MAGIC) :]:
            return head  # too short or not a checkpoint: unframe says which
        _, length, _, offset = parse_header(head)
        if length > MAX_BODY_BYTES:
            raise Corrupt(f"header says a {length}-byte body, more than the {MAX_BODY_BYTES}-byte cap")
        found = os.fstat(fh.fileno()).st_size - offset
        if found < length:
            raise Corrupt(f"truncated: header says {length} body bytes, found {found}")
        if found > length:
            raise Corrupt(f"{found - length} unexpected bytes after the body")
        fh.seek(0)
        return fh.read(offset + length + 1)


def unframe(data: bytes) -> tuple[float, bytes]:
    """Check magic, header, length and checksum; return ``(created_s, body)``.

    Raises Corrupt.
    """
    digest, length, created, offset = parse_header(data)
    body = data[offset:]
    if len(body) < length:
        raise Corrupt(f"truncated: header says {length} body bytes, found {len(body)}")
    if len(body) > length:
        raise Corrupt(f"{len(body) - length} unexpected bytes after the body")
    if hashlib.sha256(body).hexdigest() != digest:
        raise Corrupt("SHA-256 of the body does not match the header")
    return created, body


def peek_created(path: Path) -> float:
    """``created_s`` from a file's header, or nan when it cannot be read; never raises."""
    try:
        with path.open("rb") as fh:
            head = fh.read(len(MAGIC) + _MAX_HEADER_LEN)
        return parse_header(head)[2]
    except (OSError, Corrupt):
        return math.nan


# ---------------------------------------------------------------------- body encoding


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _float_bits(value: float) -> str:
    # The raw IEEE-754 bits keep every float exact, including -0.0 and NaN sign and payload.
    return struct.pack("<d", value).hex()


def _bits_float(bits: object, where: str) -> float:
    if not isinstance(bits, str) or len(bits) != 16:
        raise Corrupt(f"{where}: bad float encoding")
    try:
        return float(struct.unpack("<d", bytes.fromhex(bits))[0])
    except ValueError:
        raise Corrupt(f"{where}: bad float encoding") from None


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


def encode_body(payload: Mapping[str, Any], created: float) -> bytes:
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
            raise Corrupt(f"{where}: reference to a missing array")
        if ref in self.used:
            raise Corrupt(f"{where}: array referenced twice")
        self.used.add(ref)
        with self._zf.open(f"{ref}.npy") as member:
            # allow_pickle=False is the whole point: an object array raises ValueError here.
            array = np.lib.format.read_array(member, allow_pickle=False)
        if array.dtype.hasobject:  # defence in depth; read_array already refuses these
            raise Corrupt(f"{where}: object array refused")
        return array

    def node(self, node: object, where: str) -> Any:
        if not isinstance(node, dict) or not isinstance(node.get("t"), str):
            raise Corrupt(f"{where or '<root>'}: malformed structure node")
        kind = node["t"]
        keys = set(node)
        expected = {"none": {"t"}, "array": {"t", "ref"}, "npscalar": {"t", "ref"}}.get(kind, {"t", "v"})
        if keys != expected:
            raise Corrupt(f"{where or '<root>'}: malformed {kind!r} node")
        value = node.get("v")
        if kind == "dict":
            if not isinstance(value, dict):
                raise Corrupt(f"{where or '<root>'}: malformed dict node")
            return {key: self.node(sub, _join(where, key)) for key, sub in value.items()}
        if kind == "array":
            return self._array(node["ref"], where)
        if kind == "npscalar":
            array = self._array(node["ref"], where)
            if array.shape != ():
                raise Corrupt(f"{where}: numpy scalar stored with shape {array.shape}")
            return array[()]
        if kind == "list":
            if not isinstance(value, list):
                raise Corrupt(f"{where}: malformed list node")
            return [self._scalar(element, f"{where}[{i}]") for i, element in enumerate(value)]
        return self._scalar(node, where)

    def _scalar(self, node: object, where: str) -> Any:
        if not isinstance(node, dict):
            raise Corrupt(f"{where}: malformed scalar node")
        kind = node.get("t")
        value = node.get("v")
        if kind == "none" and set(node) == {"t"}:
            return None
        if set(node) != {"t", "v"}:
            raise Corrupt(f"{where}: malformed scalar node")
        if kind == "bool" and type(value) is bool:
            return value
        if kind == "int" and type(value) is int:
            return value
        if kind == "float":
            return _bits_float(value, where)
        if kind == "str" and type(value) is str:
            return value
        raise Corrupt(f"{where}: malformed {kind!r} node")


def decode_body(body: bytes, header_created: float) -> dict[str, Any]:
    """Decode a checksum-verified body; raise Corrupt on any failure."""
    try:
        return decode_body_unchecked(body, header_created)
    except Corrupt:
        raise
    except Exception as exc:
        # The body passed its checksum, so anything the ZIP, .npy or JSON readers raise means the
        # file is not a checkpoint we can understand; their failure modes are open-ended
        # (BadZipFile, ValueError for pickled data, KeyError, EOFError, ...).
        raise Corrupt(f"body cannot be decoded: {type(exc).__name__}: {exc}") from exc


def decode_body_unchecked(body: bytes, header_created: float) -> dict[str, Any]:
    with zipfile.ZipFile(io.BytesIO(body)) as zf:
        names = zf.namelist()
        if len(names) != len(set(names)):
            raise Corrupt("duplicate archive members")
        if _STRUCTURE_MEMBER not in names:
            raise Corrupt(f"no {_STRUCTURE_MEMBER} in the body")
        refs: set[str] = set()
        for name in names:
            if name == _STRUCTURE_MEMBER:
                continue
            ref, dot, ext = name.rpartition(".")
            if dot != "." or ext != "npy" or not _ARRAY_REF_RE.fullmatch(ref):
                raise Corrupt(f"unexpected archive member {name!r}")
            refs.add(ref)
        structure = json.loads(zf.read(_STRUCTURE_MEMBER).decode("ascii"))
        if not isinstance(structure, dict) or set(structure) != {"format", "created_s", "root"}:
            raise Corrupt("malformed structure document")
        if structure["format"] != _FORMAT_VERSION:
            raise Corrupt(f"unknown body format {structure['format']!r}")
        created = _bits_float(structure["created_s"], "created_s")
        # created_s in the header is outside the checksum; the copy in the body vouches for it.
        if created != header_created:
            raise Corrupt("created_s in the header does not match the body")
        if not isinstance(structure["root"], dict) or structure["root"].get("t") != "dict":
            raise Corrupt("root of the payload is not a dict")
        decoder = _Decoder(zf, refs)
        payload = decoder.node(structure["root"], "")
        if decoder.used != refs:
            raise Corrupt(f"{len(refs - decoder.used)} unreferenced arrays in the body")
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
        created, body = unframe(data)
        return decode_body(body, created)
    except Corrupt as exc:
        raise CorruptCheckpointError(path, str(exc)) from exc
