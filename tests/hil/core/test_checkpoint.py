"""Tests for hil.core.checkpoint: exact round trips, pruning, corruption fallback, atomic writes."""

from __future__ import annotations

import errno
import hashlib
import io
import logging
import os
import re
import struct
import zipfile
from collections.abc import Callable, Iterator
from itertools import count
from pathlib import Path
from typing import Any

import hypothesis.extra.numpy as npst
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.common.errors import CheckpointError, CorruptCheckpointError, HilError
from hil.core.checkpoint import CheckpointInfo, CheckpointStore

MAGIC = b"HILCKPT1\n"


# ---------------------------------------------------------------------- helpers


def assert_identical(got: Any, want: Any, where: str = "<root>") -> None:
    """Exact equality: same Python types, dict key order, dtypes, shapes and bits."""
    assert type(got) is type(want), f"{where}: {type(got).__name__} != {type(want).__name__}"
    if isinstance(want, dict):
        assert list(got) == list(want), f"{where}: keys differ"
        for key in want:
            assert_identical(got[key], want[key], f"{where}.{key}")
    elif isinstance(want, list):
        assert len(got) == len(want), f"{where}: lengths differ"
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_identical(g, w, f"{where}[{i}]")
    elif isinstance(want, np.ndarray | np.generic):
        # dtype.str includes the byte order; tobytes compares NaN payloads and -0.0 bit for bit.
        assert got.dtype == want.dtype and got.dtype.str == want.dtype.str, f"{where}: dtype"
        assert got.shape == want.shape, f"{where}: shape"
        assert np.asarray(got).tobytes() == np.asarray(want).tobytes(), f"{where}: values"
    elif isinstance(want, float):
        assert struct.pack("<d", got) == struct.pack("<d", want), f"{where}: {got!r} != {want!r}"
    else:
        assert got == want, f"{where}: {got!r} != {want!r}"


def split_file(path: Path) -> tuple[bytes, bytes, bytes]:
    """(magic line, header line, body) of a checkpoint file, per the documented format."""
    data = path.read_bytes()
    magic_end = data.index(b"\n") + 1
    header_end = data.index(b"\n", magic_end) + 1
    return data[:magic_end], data[magic_end:header_end], data[header_end:]


def frame(body: bytes, created_s: float) -> bytes:
    """A well-framed checkpoint file around ``body`` (valid checksum and length)."""
    header = f"sha256={hashlib.sha256(body).hexdigest()} length={len(body)} created_s={created_s!r}\n"
    return MAGIC + header.encode("ascii") + body


def files(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir()) if directory.exists() else []


class Reports:
    """on_corrupt callback that records what it was given."""

    def __init__(self) -> None:
        self.errors: list[CorruptCheckpointError] = []

    def __call__(self, err: CorruptCheckpointError) -> None:
        self.errors.append(err)

    @property
    def paths(self) -> list[str]:
        return [e.path for e in self.errors]


@pytest.fixture
def ckdir(tmp_path: Path) -> Path:
    # A not-yet-existing nested directory: save() must create it with its parents.
    return tmp_path / "var" / "checkpoints"


def full_payload() -> dict[str, Any]:
    return {
        "learner": {
            "kind": "srv-boxes",
            "version": 1,
            "theta": np.linspace(-1.0, 1.0, 180),
            "hyper": {"alpha": 0.5, "gamma": 1.0, "big": 2**70, "neg_zero": -0.0},
        },
        "filter": {
            "P": np.array([[1.0, np.nan], [np.inf, -np.inf]], dtype=np.float32),
            "x": np.array(3.25),  # 0-d
            "mask": np.array([True, False, True]),
            "counts": np.array([[-128, 0, 127]], dtype=np.int8),
            "big_endian": np.arange(4, dtype=">u4"),
            "labels": np.array(["a", "beta"]),
            "empty": np.zeros((0, 3), dtype=np.int16),
            "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
            "strided": np.arange(10)[::3],
            "cplx": np.array([1 + 2j, np.nan * 1j]),
        },
        "progress": {"ticks": 1234, "failures": 7, "done": False, "ok": True, "note": None},
        "scalars": {
            "nan": float("nan"),
            "neg_nan": -float("nan"),  # sign bit set: only a bit-exact encoding keeps it
            "inf": float("inf"),
            "ninf": float("-inf"),
            "text": "µ-Rig ✓",
            "empty": "",
            "np_f32": np.float32(1.5),
            "np_i64": np.int64(-3),
            "np_bool": np.bool_(True),
        },
        "lists": {
            "mixed": [1, 2.5, True, None, "x", float("nan")],
            "empty": [],
        },
        "empty_dict": {},
        "": {"odd.key/with sep": 1},
    }


# ---------------------------------------------------------------------- round trip


def test_round_trip_restores_every_leaf_type_exactly(ckdir: Path) -> None:
    store = CheckpointStore(ckdir)
    payload = full_payload()
    info = store.save(payload, created_s=12.5)

    loaded = store.load_latest()
    assert loaded is not None
    got, got_info = loaded
    assert got_info == info == CheckpointInfo(path=ckdir / "ckpt-00000001.ckpt", sequence=1, created_s=12.5)
    assert_identical(got, payload)
    assert got["filter"]["x"].shape == ()
    assert type(got["progress"]["ticks"]) is int and type(got["progress"]["done"]) is bool


_ARRAY_DTYPES = st.one_of(
    npst.boolean_dtypes(),
    npst.integer_dtypes(endianness="?"),
    npst.unsigned_integer_dtypes(endianness="?"),
    npst.floating_dtypes(endianness="?"),
    npst.complex_number_dtypes(endianness="?"),
    npst.datetime64_dtypes(),
    npst.unicode_string_dtypes(max_len=4),
    npst.byte_string_dtypes(max_len=4),
)
_dirs = count()


@settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    array=npst.arrays(
        dtype=_ARRAY_DTYPES, shape=npst.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4)
    )
)
def test_round_trip_arbitrary_arrays_is_bit_exact(tmp_path: Path, array: np.ndarray) -> None:
    store = CheckpointStore(tmp_path / f"ex{next(_dirs)}")
    store.save({"a": {"b": array}}, created_s=0.0)
    loaded = store.load_latest()
    assert loaded is not None
    assert_identical(loaded[0], {"a": {"b": array}})


def test_file_has_magic_header_and_checksummed_body(ckdir: Path) -> None:
    info = CheckpointStore(ckdir, prefix="rig7").save({"x": np.arange(3)}, created_s=99.125)
    assert info.path == ckdir / "rig7-00000001.ckpt"
    magic, header, body = split_file(info.path)
    assert magic == MAGIC
    m = re.fullmatch(rb"sha256=([0-9a-f]{64}) length=([0-9]+) created_s=(\S+)\n", header)
    assert m is not None, header
    assert m.group(1).decode() == hashlib.sha256(body).hexdigest()
    assert int(m.group(2)) == len(body)
    assert float(m.group(3)) == 99.125
    # The body is an npz-style ZIP; nothing in it is a pickle.
    with zipfile.ZipFile(io.BytesIO(body)) as zf:
        assert all(name.endswith((".npy", ".json")) for name in zf.namelist())


# ---------------------------------------------------------------------- keep / sequence


def test_keep_prunes_to_newest(ckdir: Path) -> None:
    store = CheckpointStore(ckdir, keep=2)
    for i in range(5):
        store.save({"i": i}, created_s=float(i))
    assert [c.sequence for c in store.list()] == [4, 5]
    assert files(ckdir) == ["ckpt-00000004.ckpt", "ckpt-00000005.ckpt"]
    assert [c.created_s for c in store.list()] == [3.0, 4.0]
    loaded = store.load_latest()
    assert loaded is not None and loaded[0] == {"i": 4}


def test_sequence_continues_after_recreating_store(ckdir: Path) -> None:
    CheckpointStore(ckdir, keep=3).save({"run": 1}, created_s=1.0)
    CheckpointStore(ckdir, keep=3).save({"run": 1}, created_s=2.0)

    restarted = CheckpointStore(ckdir, keep=3)
    info = restarted.save({"run": 2}, created_s=3.0)
    assert info.sequence == 3
    assert [c.sequence for c in restarted.list()] == [1, 2, 3]
    restarted.save({"run": 2}, created_s=4.0)
    assert [c.sequence for c in restarted.list()] == [2, 3, 4]
    loaded = CheckpointStore(ckdir).load_latest()
    assert loaded is not None and loaded[1].sequence == 4


def test_prefixes_do_not_interfere(ckdir: Path) -> None:
    a = CheckpointStore(ckdir, keep=1, prefix="ckpt")
    b = CheckpointStore(ckdir, keep=1, prefix="ckpt-b")
    a.save({"who": "a"}, created_s=0.0)
    b.save({"who": "b"}, created_s=0.0)
    a.save({"who": "a"}, created_s=1.0)
    assert files(ckdir) == ["ckpt-00000002.ckpt", "ckpt-b-00000001.ckpt"]
    assert b.load_latest() is not None and b.load_latest()[0] == {"who": "b"}  # type: ignore[index]


@pytest.mark.parametrize("keep", [0, -1])
def test_keep_below_one_is_rejected(ckdir: Path, keep: int) -> None:
    with pytest.raises(ValueError, match="keep"):
        CheckpointStore(ckdir, keep=keep)


@pytest.mark.parametrize("prefix", ["", ".hidden", "a/b", "-x"])
def test_bad_prefix_is_rejected(ckdir: Path, prefix: str) -> None:
    with pytest.raises(ValueError, match="prefix"):
        CheckpointStore(ckdir, prefix=prefix)


@pytest.mark.parametrize("created_s", [float("nan"), float("inf")])
def test_created_s_must_be_finite(ckdir: Path, created_s: float) -> None:
    with pytest.raises(ValueError, match="created_s"):
        CheckpointStore(ckdir).save({"x": 1}, created_s=created_s)
    assert files(ckdir) == []


def test_empty_or_missing_directory(ckdir: Path) -> None:
    store = CheckpointStore(ckdir)
    assert store.list() == []
    assert store.load_latest() is None
    assert store.clear() == 0
    ckdir.mkdir(parents=True)
    (ckdir / "notes.txt").write_text("not a checkpoint")
    (ckdir / "ckpt-1.ckpt").write_bytes(b"")  # not the canonical 8-digit name
    assert store.list() == []
    assert store.load_latest() is None


def test_clear_removes_all_of_this_prefix_only(ckdir: Path) -> None:
    store = CheckpointStore(ckdir, keep=5)
    other = CheckpointStore(ckdir, prefix="other")
    for i in range(3):
        store.save({"i": i}, created_s=0.0)
    other.save({"o": 1}, created_s=0.0)
    (ckdir / ".ckpt-00000009-abcdef.tmp").write_bytes(b"half")
    assert store.clear() == 3
    assert files(ckdir) == ["other-00000001.ckpt"]
    assert store.load_latest() is None
    assert store.save({"i": 0}, created_s=0.0).sequence == 1


# ---------------------------------------------------------------------- corruption


def _flip_body_byte(path: Path) -> None:
    magic, header, body = split_file(path)
    i = len(body) // 2
    path.write_bytes(magic + header + body[:i] + bytes([body[i] ^ 0x01]) + body[i + 1 :])


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 10])


def _truncate_in_header(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: len(MAGIC) + 20])


def _garbage_magic(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(b"GARBAGE!\n" + data[len(MAGIC) :])


def _garbage_header(path: Path) -> None:
    magic, _, body = split_file(path)
    path.write_bytes(magic + b"sha256=zz length=-1\n" + body)


def _trailing_bytes(path: Path) -> None:
    path.write_bytes(path.read_bytes() + b"\x00")


def _tampered_created_s(path: Path) -> None:
    # created_s sits outside the checksum; the copy inside the body must catch the change.
    magic, header, body = split_file(path)
    path.write_bytes(magic + header.replace(b"created_s=2.0", b"created_s=7.0") + body)


def _empty(path: Path) -> None:
    path.write_bytes(b"")


CORRUPTIONS: dict[str, Callable[[Path], None]] = {
    "flipped body byte": _flip_body_byte,
    "truncated body": _truncate,
    "truncated header": _truncate_in_header,
    "garbage magic": _garbage_magic,
    "garbage header": _garbage_header,
    "trailing bytes": _trailing_bytes,
    "tampered created_s": _tampered_created_s,
    "empty file": _empty,
}


@pytest.mark.parametrize("corrupt", CORRUPTIONS.values(), ids=CORRUPTIONS.keys())
def test_corrupt_newest_is_reported_and_previous_loaded(ckdir: Path, corrupt: Callable[[Path], None]) -> None:
    reports = Reports()
    store = CheckpointStore(ckdir, on_corrupt=reports)
    store.save({"gen": 1, "w": np.ones(4)}, created_s=1.0)
    newest = store.save({"gen": 2, "w": np.zeros(4)}, created_s=2.0)
    corrupt(newest.path)
    damaged = newest.path.read_bytes()

    loaded = store.load_latest()

    assert loaded is not None
    payload, info = loaded
    assert info.sequence == 1 and info.created_s == 1.0
    assert_identical(payload, {"gen": 1, "w": np.ones(4)})
    assert reports.paths == [str(newest.path)]
    err = reports.errors[0]
    assert isinstance(err, CheckpointError) and isinstance(err, HilError)
    assert err.reason and str(newest.path) in str(err)
    # Never deleted or rewritten: a human may want to look at it.
    assert newest.path.read_bytes() == damaged
    # Still listed by name, and the next save continues after it rather than overwriting it.
    assert [c.sequence for c in store.list()] == [1, 2]
    assert store.save({"gen": 3}, created_s=3.0).sequence == 3
    assert newest.path.read_bytes() == damaged


def test_corrupt_reasons_are_specific(ckdir: Path) -> None:
    reports = Reports()
    store = CheckpointStore(ckdir, keep=10, on_corrupt=reports)
    for corrupt in (_trailing_bytes, _flip_body_byte, _truncate, _garbage_magic):
        corrupt(store.save({"x": np.arange(5)}, created_s=2.0).path)
    assert store.load_latest() is None
    reasons = [e.reason for e in reports.errors]  # newest first
    assert "magic" in reasons[0]
    assert "truncated" in reasons[1]
    assert "SHA-256" in reasons[2]
    assert "unexpected bytes after the body" in reasons[3]


def test_corrupt_without_callback_logs_a_warning(ckdir: Path, caplog: pytest.LogCaptureFixture) -> None:
    store = CheckpointStore(ckdir)
    store.save({"gen": 1}, created_s=1.0)
    newest = store.save({"gen": 2}, created_s=2.0)
    _flip_body_byte(newest.path)
    with caplog.at_level(logging.WARNING, logger="hil.core.checkpoint"):
        loaded = store.load_latest()
    assert loaded is not None and loaded[0] == {"gen": 1}
    records = [r for r in caplog.records if r.name == "hil.core.checkpoint"]
    assert len(records) == 1 and records[0].levelno == logging.WARNING
    assert str(newest.path) in records[0].getMessage()


def test_all_corrupt_returns_none_and_reports_each(ckdir: Path) -> None:
    reports = Reports()
    store = CheckpointStore(ckdir, keep=3, on_corrupt=reports)
    infos = [store.save({"gen": i}, created_s=float(i)) for i in range(3)]
    _flip_body_byte(infos[0].path)
    _truncate(infos[1].path)
    _garbage_magic(infos[2].path)

    assert store.load_latest() is None
    assert reports.paths == [str(i.path) for i in reversed(infos)]
    assert all(i.path.exists() for i in infos)


def test_corrupt_file_survives_later_pruning_in_the_same_process(ckdir: Path) -> None:
    reports = Reports()
    store = CheckpointStore(ckdir, keep=2, on_corrupt=reports)
    store.save({"gen": 1}, created_s=1.0)
    bad = store.save({"gen": 2}, created_s=2.0)
    _flip_body_byte(bad.path)
    assert store.load_latest() is not None
    for gen in range(3, 7):
        store.save({"gen": gen}, created_s=float(gen))
    # The corrupt file is neither pruned nor counted towards keep=2.
    assert files(ckdir) == ["ckpt-00000002.ckpt", "ckpt-00000005.ckpt", "ckpt-00000006.ckpt"]


def test_checksum_valid_but_undecodable_body_is_corrupt(ckdir: Path) -> None:
    reports = Reports()
    store = CheckpointStore(ckdir, on_corrupt=reports)
    store.save({"gen": 1}, created_s=1.0)
    bad = ckdir / "ckpt-00000002.ckpt"
    bad.write_bytes(frame(b"this is not a zip archive", 2.0))

    loaded = store.load_latest()
    assert loaded is not None and loaded[0] == {"gen": 1}
    assert reports.paths == [str(bad)]
    assert "decoded" in reports.errors[0].reason


UNPICKLED: list[str] = []


def _record_unpickling(tag: str) -> str:
    UNPICKLED.append(tag)
    return tag


class _Sentinel:
    """Unpickling this calls _record_unpickling, so any unpickle would be visible."""

    def __reduce__(self) -> tuple[Callable[[str], str], tuple[str]]:
        return _record_unpickling, ("unpickled!",)


def test_body_with_object_array_is_refused_without_unpickling(ckdir: Path) -> None:
    reports = Reports()
    store = CheckpointStore(ckdir, on_corrupt=reports)
    store.save({"w": np.ones(2)}, created_s=1.0)
    template = store.save({"w": np.ones(2)}, created_s=2.0)

    # Rebuild the newest body with every .npy member replaced by a pickled object array, keeping
    # the structure document, and re-frame it with a valid checksum: only the no-pickle rule
    # stands between this file and a successful load.
    _, _, body = split_file(template.path)
    evil = np.empty(2, dtype=object)
    evil[0], evil[1] = _Sentinel(), "x"
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(body)) as src, zipfile.ZipFile(out, "w") as dst:
        replaced = 0
        for name in src.namelist():
            if name.endswith(".npy"):
                member = io.BytesIO()
                np.lib.format.write_array(member, evil, allow_pickle=True)
                dst.writestr(name, member.getvalue())
                replaced += 1
            else:
                dst.writestr(name, src.read(name))
    assert replaced == 1
    template.path.write_bytes(frame(out.getvalue(), 2.0))
    UNPICKLED.clear()

    loaded = store.load_latest()

    assert loaded is not None and loaded[1].sequence == 1
    assert reports.paths == [str(template.path)]
    assert UNPICKLED == []


# ---------------------------------------------------------------------- temp files / failed writes


def test_leftover_temp_file_is_ignored_and_removed_by_next_save(ckdir: Path) -> None:
    store = CheckpointStore(ckdir)
    store.save({"gen": 1}, created_s=1.0)
    # What a crash between creating and renaming the temp file leaves behind.
    leftover = ckdir / ".ckpt-00000002-0123456789abcdef.tmp"
    leftover.write_bytes(frame(b"half a body", 2.0)[:20])
    foreign = ckdir / ".other-00000002-0123456789abcdef.tmp"
    foreign.write_bytes(b"someone else's")

    restarted = CheckpointStore(ckdir)
    assert [c.sequence for c in restarted.list()] == [1]
    loaded = restarted.load_latest()
    assert loaded is not None and loaded[0] == {"gen": 1}

    info = restarted.save({"gen": 2}, created_s=2.0)
    assert info.sequence == 2
    assert not leftover.exists()
    assert foreign.exists()
    assert files(ckdir) == [foreign.name, "ckpt-00000001.ckpt", "ckpt-00000002.ckpt"]


def _chmod_blocks_writes(directory: Path) -> bool:
    probe = directory / "probe"
    try:
        probe.write_bytes(b"")
    except PermissionError:
        return True
    probe.unlink()
    return False


def test_save_into_read_only_directory_raises_and_keeps_previous(ckdir: Path) -> None:
    store = CheckpointStore(ckdir, keep=1)
    store.save({"gen": 1}, created_s=1.0)
    before = files(ckdir)
    ckdir.chmod(0o500)
    try:
        if not _chmod_blocks_writes(ckdir):
            pytest.skip(
                "running as a user that chmod does not restrict (root); see the injected-failure test"
            )
        with pytest.raises(CheckpointError, match="ermission denied"):
            store.save({"gen": 2}, created_s=2.0)
    finally:
        ckdir.chmod(0o700)
    assert files(ckdir) == before
    loaded = store.load_latest()
    assert loaded is not None and loaded[0] == {"gen": 1}


class _FailingFile:
    """Wraps a real file; writes half of the data, then fails like a full disk."""

    def __init__(self, real: Any) -> None:
        self._real = real

    def write(self, data: bytes) -> int:
        self._real.write(data[: len(data) // 2])
        self._real.flush()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._real, name)

    def __enter__(self) -> _FailingFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self._real.close()


@pytest.fixture
def inject_failure(monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[[str], None]]:
    """Make one step of the atomic write fail with ENOSPC (works as root, unlike chmod)."""

    def enospc(*_: object, **__: object) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def install(step: str) -> None:
        if step == "write":
            real_fdopen = os.fdopen
            monkeypatch.setattr(os, "fdopen", lambda fd, *a, **k: _FailingFile(real_fdopen(fd, *a, **k)))
        elif step in ("fsync file", "fsync directory"):
            real_fsync = os.fsync
            calls = count(1)
            fail_on = 1 if step == "fsync file" else 2  # the file is synced first, then the directory

            def fsync(fd: int) -> None:
                if next(calls) == fail_on:
                    enospc()
                real_fsync(fd)

            monkeypatch.setattr(os, "fsync", fsync)
        elif step == "replace":
            monkeypatch.setattr(os, "replace", enospc)
        else:  # pragma: no cover - test bug
            raise AssertionError(step)

    yield install
    monkeypatch.undo()


@pytest.mark.parametrize("step", ["write", "fsync file", "replace", "fsync directory"])
def test_failed_write_raises_and_leaves_previous_set_intact(
    ckdir: Path, inject_failure: Callable[[str], None], step: str
) -> None:
    store = CheckpointStore(ckdir, keep=1)
    store.save({"gen": 1, "w": np.arange(3.0)}, created_s=1.0)
    before = {p.name: p.read_bytes() for p in ckdir.iterdir()}

    inject_failure(step)
    with pytest.raises(CheckpointError, match="No space left") as excinfo:
        store.save({"gen": 2, "w": np.arange(1000.0)}, created_s=2.0)
    assert isinstance(excinfo.value.__cause__, OSError)
    assert excinfo.value.__cause__.errno == errno.ENOSPC

    # keep=1 would have pruned gen 1; nothing of sequence 2 (final or temp) may remain.
    assert {p.name: p.read_bytes() for p in ckdir.iterdir()} == before
    assert not (ckdir / "ckpt-00000002.ckpt").exists()
    loaded = store.load_latest()
    assert loaded is not None
    assert_identical(loaded[0], {"gen": 1, "w": np.arange(3.0)})


def test_save_works_again_after_a_failed_write(ckdir: Path, inject_failure: Callable[[str], None]) -> None:
    store = CheckpointStore(ckdir, keep=1)
    store.save({"gen": 1}, created_s=1.0)
    inject_failure("fsync file")
    with pytest.raises(CheckpointError):
        store.save({"gen": 2}, created_s=2.0)
    info = store.save({"gen": 2}, created_s=2.0)  # the patched fsync fails only once
    assert info.sequence == 2
    assert files(ckdir) == ["ckpt-00000002.ckpt"]


# ---------------------------------------------------------------------- unsupported payloads


class _MyInt(int):
    pass


UNSUPPORTED: dict[str, tuple[dict[str, Any], str]] = {
    "object array": ({"learner": {"bad": np.array([1, "a"], dtype=object)}}, "learner.bad"),
    "set": ({"learner": {"hyper": {"bad": {1, 2}}}}, "learner.hyper.bad"),
    "tuple": ({"bad": (1, 2)}, "bad"),
    "bytes": ({"a": {"bad": b"raw"}}, "a.bad"),
    "complex": ({"bad": 1 + 2j}, "bad"),
    "int subclass": ({"bad": _MyInt(3)}, "bad"),
    "nested list": ({"a": {"bad": [1, [2]]}}, "a.bad[1]"),
    "array in list": ({"bad": [np.zeros(2)]}, "bad[0]"),
    "non-str key": ({"a": {3: "x"}}, "a.3"),
    "masked array": ({"bad": np.ma.masked_array([1, 2], mask=[0, 1])}, "bad"),
}


@pytest.mark.parametrize(("payload", "key"), UNSUPPORTED.values(), ids=UNSUPPORTED.keys())
def test_unsupported_leaf_raises_naming_the_key(ckdir: Path, payload: dict[str, Any], key: str) -> None:
    with pytest.raises(CheckpointError, match=re.escape(key)):
        CheckpointStore(ckdir).save(payload, created_s=0.0)
    assert files(ckdir) == []


def test_unsupported_leaf_does_not_disturb_existing_checkpoints(ckdir: Path) -> None:
    store = CheckpointStore(ckdir, keep=1)
    store.save({"gen": 1}, created_s=1.0)
    with pytest.raises(CheckpointError, match="gen"):
        store.save({"gen": {2}}, created_s=2.0)
    assert files(ckdir) == ["ckpt-00000001.ckpt"]


def test_self_referencing_payload_raises(ckdir: Path) -> None:
    payload: dict[str, Any] = {"a": {}}
    payload["a"]["loop"] = payload
    with pytest.raises(CheckpointError, match=re.escape("a.loop")):
        CheckpointStore(ckdir).save(payload, created_s=0.0)


def test_a_huge_checkpoint_is_refused_from_its_header_without_being_read(
    ckdir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import hil.core.checkpoint_format as ck

    reports = Reports()
    store = CheckpointStore(ckdir, on_corrupt=reports)
    store.save({"gen": 1}, created_s=1.0)
    big = store.save({"gen": 2, "w": np.zeros(1000)}, created_s=2.0).path
    monkeypatch.setattr(ck, "MAX_BODY_BYTES", 1000)  # the 8000-byte array is over it
    reads: list[int] = []
    real_open = Path.open

    def counting_open(self: Path, *a: object, **k: object) -> object:
        fh = real_open(self, *a, **k)  # type: ignore[call-overload]
        if self == big:
            real_read = fh.read
            fh.read = lambda n=-1: reads.append(n) or real_read(n)  # type: ignore[method-assign]
        return fh

    monkeypatch.setattr(Path, "open", counting_open)
    payload, _ = store.load_latest()  # type: ignore[misc]
    assert payload["gen"] == 1
    assert "cap" in reports.errors[0].reason
    assert reads and all(0 < n <= 512 for n in reads)  # the header only, never the body
