"""ChunkedMcapReader gives what rosbags' McapReader gives (messages, order, errors), on files written
by rosbags and by the mcap library (lz4 and zstd chunks, with CRCs)."""
from __future__ import annotations

from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.storage_mcap import McapReader

from arm_ros.core.time import NS
from arm_ros.io.mcap_chunks import ChunkedMcapReader
from arm_ros.testing.synthetic import SyntheticSpec, write_synthetic


def recopy(src: Path, dst: Path, compression: CompressionType, swap: bool = False) -> Path:
    """`src` rewritten by the mcap library: small chunks (so windows span several), its compression, CRCs;
    `swap`: each pair of messages written in reverse (MCAP allows chunks out of time order)."""
    with src.open("rb") as f, dst.open("wb") as out:
        reader = make_reader(f)
        writer = Writer(out, chunk_size=8 * 1024, compression=compression)
        writer.start(profile="ros2", library="test")
        schemas, channels = {}, {}
        records = list(reader.iter_messages(log_time_order=False))
        if swap:
            records[0:-1:2], records[1::2] = records[1::2], records[0:-1:2]
        for schema, channel, message in records:
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas[schema.id], channel.metadata)
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                               message.sequence)
        writer.finish()
    return dst


@pytest.fixture(scope="module")
def mcap_files(tmp_path_factory, trossen) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("mcap_chunks")
    bag = write_synthetic(tmp / "ep", trossen, SyntheticSpec(duration_s=4.0, encoding="jpeg"))
    (rosbags_file,) = bag.glob("*.mcap")
    files = {"rosbags": rosbags_file}
    for kind in (CompressionType.NONE, CompressionType.LZ4, CompressionType.ZSTD):
        files[kind.name.lower()] = recopy(rosbags_file, tmp / f"{kind.name.lower()}.mcap", kind)
    files["swapped"] = recopy(rosbags_file, tmp / "swapped.mcap", CompressionType.ZSTD, swap=True)
    return files


def read_all(reader_type: type[McapReader], path: Path, topics: set[str] | None, start: int | None,
             stop: int | None) -> list[tuple[str, int, bytes]]:
    reader = reader_type(path)
    reader.open()
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages(conns, start, stop)]
    finally:
        reader.close()


@pytest.mark.parametrize("kind", ["rosbags", "none", "lz4", "zstd", "swapped"])
def test_same_messages_as_rosbags(mcap_files, kind: str):
    path = mcap_files[kind]
    reader = McapReader(path)
    reader.open()
    first, chunks = reader.metadata.start_time, len(reader.chunks)
    reader.close()
    if kind != "rosbags":
        assert chunks > 10  # windows below cross chunk boundaries
    cams = {"/cam_high/compressed", "/cam_left_wrist/compressed"}
    windows = [(None, None), (first + NS // 2, first + 2 * NS + 50_000_000), (first + 3 * NS, None),
               (None, first + NS), (first + 10 * NS, None)]
    for topics in (None, cams, {"/follower_left/joint_states"}):
        for start, stop in windows:
            ours = read_all(ChunkedMcapReader, path, topics, start, stop)
            assert ours == read_all(McapReader, path, topics, start, stop), (topics, start, stop)
            assert start is None or start < first + 5 * NS and ours or not ours


def test_damaged_chunk_is_refused(mcap_files, tmp_path: Path):
    data = bytearray(mcap_files["none"].read_bytes())
    reader = McapReader(mcap_files["none"])
    reader.open()
    chunk = reader.chunks[3]
    reader.close()
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF  # inside the chunk's records
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    for reader_type in (McapReader, ChunkedMcapReader):
        with pytest.raises(ReaderError, match="checksum"):
            read_all(reader_type, bad, None, None, None)
    # a window before the damaged chunk still reads
    assert read_all(ChunkedMcapReader, bad, None, None, chunk.message_start_time - 1)
