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
import logging
import os
import re
import secrets
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.common.errors import CheckpointError, CorruptCheckpointError
from hil.core.checkpoint_format import (
    MAGIC,
    Corrupt,
    check_created,
    decode_body,
    encode_body,
    fsync_directory,
    peek_created,
    read_capped,
    unframe,
)
from hil.core.checkpoint_format import read_checkpoint as read_checkpoint

__all__ = ["CheckpointInfo", "CheckpointStore", "first_nonfinite", "layout_mismatch", "read_checkpoint"]

_log = logging.getLogger("hil.core.checkpoint")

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
        created = check_created(created_s)
        # Encode before touching the disk, so an unsupported payload changes nothing.
        body = encode_body(payload, created)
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
                data = read_capped(path)
            except FileNotFoundError:
                continue  # removed between listing and reading: not a checkpoint any more
            except Corrupt as exc:
                self._corrupt.add(path)
                self._report(CorruptCheckpointError(path, str(exc)))
                continue
            except OSError as exc:
                raise CheckpointError(f"{path}: cannot read checkpoint: {exc}") from exc
            try:
                created, body = unframe(data)
                payload = decode_body(body, created)
                if validate is not None:
                    try:
                        validate(payload)
                    except ValueError as exc:
                        raise Corrupt(f"content: {exc}") from None
            except Corrupt as exc:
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
            CheckpointInfo(path=path, sequence=seq, created_s=peek_created(path))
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
            fsync_directory(self.directory)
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
