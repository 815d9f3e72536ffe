"""Recordings as untrusted input: streamed, sizes capped, garbage skipped or one RecordingError."""

from __future__ import annotations

import json
import math
import random
import struct
import tracemalloc
import zlib
from pathlib import Path

import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import Channel, Chunk, Header, McapRecord, Message

from hil.common.errors import RecordingError
from hil.telemetry.session_mcap import SessionFile
from sim_backends.recording import MAX_MESSAGE_BYTES, RecordingReader, number, scan, ticks

MAGIC = b"\x89MCAP0\r\n"
TOPIC = "hil/r/telemetry"


def build(*records: McapRecord) -> bytes:
    builder = RecordBuilder()
    for record in records:
        record.write(builder)
    data: bytes = builder.end()
    return data


def tick(k: int, **fields: object) -> bytes:
    return json.dumps({"t": 0.05 * k, "tick": k, "force_mN": 100.0 + k, **fields}).encode()


def message(data: bytes, k: int = 0) -> Message:
    return Message(channel_id=1, log_time=k, data=data, publish_time=k, sequence=k)


def recording(path: Path, *records: McapRecord) -> Path:
    """An MCAP file without footer (as a killed recorder leaves one): header, channel, records."""
    channel = Channel(id=1, topic=TOPIC, message_encoding="json", metadata={}, schema_id=0)
    path.write_bytes(MAGIC + build(Header(profile="", library="test"), channel, *records))
    return path


def chunk(inner: bytes, *, size: int | None = None, compression: str = "") -> Chunk:
    data = zstandard.ZstdCompressor().compress(inner) if compression == "zstd" else inner
    return Chunk(
        compression=compression,
        data=data,
        message_end_time=0,
        message_start_time=0,
        uncompressed_crc=zlib.crc32(inner),
        uncompressed_size=len(inner) if size is None else size,
    )


def played(path: Path) -> list[dict[str, object]]:
    return list(ticks(RecordingReader(path), "r"))


def test_chunks_and_records_that_lie_about_their_size_stop_the_reading_not_the_memory(tmp_path: Path) -> None:
    good = message(tick(0))
    bomb = zstandard.ZstdCompressor().compress(b"\0" * (256 * 2**20))  # 256 MiB of zeros in ~8 KB
    cases = {
        "huge": chunk(build(message(tick(1))), size=2**40),
        "bomb": Chunk("zstd", bomb, 0, 0, 0, 1000),
        "lz4": chunk(build(message(tick(1))), compression="lz4"),  # not lz4 data at all
        "crc": Chunk("", build(message(tick(1))), 0, 0, 12345, len(build(message(tick(1))))),
    }
    tracemalloc.start()
    try:
        for name, lie in cases.items():
            path = recording(tmp_path / f"{name}.mcap", good, lie, message(tick(2)))
            reader = RecordingReader(path)
            assert [t["tick"] for t in ticks(reader, "r")] == [0], name
            assert reader.truncated is not None, name
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20  # none of the claimed sizes was allocated
    # A record of 2**62 bytes is refused before it is read.
    path = tmp_path / "record.mcap"
    path.write_bytes(recording(path, good).read_bytes() + struct.pack("<BQ", 0x05, 2**62) + b"\0" * 64)
    reader = RecordingReader(path)
    assert len(played(path)) == 1
    list(reader.messages())
    assert reader.truncated is not None and "exceeds limit" in reader.truncated


def test_a_chunk_reads_whole_and_a_zstd_chunk_is_inflated(tmp_path: Path) -> None:
    inner = build(message(tick(1), 1), message(tick(2), 2))
    path = recording(tmp_path / "ok.mcap", message(tick(0)), chunk(inner, compression="zstd"))
    assert [t["tick"] for t in played(path)] == [0, 1, 2]


def test_garbage_messages_are_skipped_and_garbage_values_are_nan(tmp_path: Path) -> None:
    garbage = [
        b"not json",
        b"\xff\xfe",
        b"[1, 2]",
        b'{"t": "soon", "tick": 1}',
        b'{"tick": 2}',
        b"[" * 100_000,
        b'{"t": 0.1, "pad": "' + b"x" * MAX_MESSAGE_BYTES + b'"}',
    ]
    odd = tick(3, force_mN="heavy", slip=True, big=10**400, inf=1e999)
    path = recording(tmp_path / "g.mcap", message(tick(0)), *(message(g) for g in garbage), message(odd))
    found = scan(path)
    assert found.rigs["r"].ticks == 2
    assert found.reader.skipped == 5  # not UTF-8, not JSON, not an object, too deep, too large
    got = played(path)
    assert [t["tick"] for t in got] == [0, 3]
    assert [number(got[1].get(name)) for name in ("force_mN", "slip", "big")] == pytest.approx(
        [math.nan] * 3, nan_ok=True
    )
    assert number(got[1]["inf"]) == math.inf  # JSON's 1e999: a number, which the filter judges


def test_a_mangled_recording_never_raises_anything_but_one_recording_error(tmp_path: Path) -> None:
    source = tmp_path / "source.mcap"
    sink = SessionFile(source, "r", chunk_size=2048)
    sink.describe([("force_mN", "mN"), ("slip_mm_s", "mm/s")], [("force_mN", "mN")])
    for k in range(200):
        sink.publish_tick(
            (0.017 * k, k, [1.0 * k, 0.5], [1.0 * k], 0.1, 0.1, 0.0, False, (), 0.0, 0.0, "active")
        )
    sink.close()
    data = source.read_bytes()
    rng = random.Random(7)
    outcomes = {"read": 0, "refused": 0}
    for i in range(150):
        mangled = bytearray(data)
        for _ in range(rng.randint(1, 12)):
            at = rng.randrange(len(mangled))
            if rng.random() < 0.8:
                mangled[at : at + rng.randint(1, 8)] = rng.randbytes(rng.randint(1, 8))
            else:
                del mangled[at:]
        path = tmp_path / f"m{i % 4}.mcap"
        path.write_bytes(bytes(mangled))
        try:
            found = scan(path)
            for info in found.rigs.values():
                assert info.ticks <= 200
            list(ticks(RecordingReader(path), "r"))
            outcomes["read"] += 1
        except RecordingError as exc:
            assert "\n" not in str(exc)
            outcomes["refused"] += 1
    assert outcomes["read"] > 0


def test_fields_that_cannot_name_a_sensor_are_no_sensors(tmp_path: Path) -> None:
    first = tick(0, **{"bad.name": 1.0, "x" * 200: 2.0, "mode": 3.0, "nested": {"a": 1}, "ok_2": None})
    status = Channel(id=2, topic="hil/r/status", message_encoding="json", metadata={}, schema_id=0)
    lying = json.dumps({"rig_kind": "tractor", "sensors": [{"name": "x" * 200, "unit": "m"}]}).encode()
    path = recording(tmp_path / "names.mcap", message(first), status, Message(2, 0, lying, 0, 0))
    info = scan(path).select(None)
    assert info.sensors == [("force_mN", ""), ("ok_2", "")]  # the status names none of them: no units
    assert (info.rig_kind, info.rig_kind_from) == (None, "unknown")  # no rig kind of hil's
