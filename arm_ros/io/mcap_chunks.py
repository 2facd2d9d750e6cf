"""MCAP messages read from chunks without copying every record: rosbags' McapReader, a little faster.

rosbags parses each chunk it touches record by record through BytesIO copies, and checks a chunk's
CRC each time it reads it, so every 1 Hz tick, which wants a half-second window of five streams,
pays for every message of the chunks around it, and the stamps pass that follows pays again.
Here a chunk is read in one piece, checked (size; its CRC once per file), kept while the next
ticks still need it, and scanned with struct offsets; only the records wanted are sliced out,
still without a copy. That takes ~6 % off `arm annotate`'s decode thread (0.53 vs 0.56 s for
3 x 66 steps at 224 px), time the encoder gets back on a machine whose every core it uses. The
index, the connections and the metadata are rosbags' own, and so is the order messages come in.
"""
from __future__ import annotations

import heapq
import struct
from collections import OrderedDict
from collections.abc import Collection, Iterator
from zlib import crc32

from rosbags.interfaces import Connection
from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.storage_mcap import DECOMPRESSORS, ChunkInfo, McapReader

CHUNKS_KEPT = 4  # a tick's window spans one or two ~1 MB chunks; the next tick starts in the last of them
_MESSAGE = 0x05
_RECORD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQ")  # channel id, sequence, log time (then publish time, data)
_MESSAGE_HEAD_SIZE = 22


class ChunkedMcapReader(McapReader):
    """McapReader whose messages() reads an indexed file's chunks in one piece each (see the module)."""

    def open(self) -> None:
        super().open()
        self._kept: OrderedDict[int, memoryview] = OrderedDict()
        self._verified: set[int] = set()  # chunks whose CRC matched: a second pass (stamps) skips the check

    def close(self) -> None:
        self._kept.clear()
        super().close()

    def messages(self, connections: Collection[Connection], start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[Connection, int, memoryview]]:
        """(connection, log time, CDR bytes as a memoryview into the chunk) in [start, stop), in time order."""
        if not self.chunks:  # an unindexed file is scanned as rosbags does it
            yield from super().messages(connections, start, stop)
            return
        wanted = {c.id: c for c in connections}
        lo, hi = -1 if start is None else start, 2 ** 64 if stop is None else stop
        streams = [self._chunk_messages(chunk, wanted, lo, hi) for chunk in self.chunks
                   if lo <= chunk.message_end_time and chunk.message_start_time < hi
                   and any(chunk.channel_count.get(cid, 0) for cid in wanted)]
        for log_time, _, conn, data in heapq.merge(*streams, key=lambda m: (m[0], m[1])):
            if conn is not None:
                yield conn, log_time, data

    def _chunk_messages(self, chunk: ChunkInfo, wanted: dict[int, Connection], lo: int, hi: int
                        ) -> Iterator[tuple[int, int, Connection | None, memoryview | None]]:
        """The chunk's messages of `wanted` channels in [lo, hi), sorted by log time (stably: ties keep the
        file's order), each with the chunk's offset (the order between chunks at equal times). A placeholder
        at the chunk's start time comes first, so that merging the chunks reads each only when its turn
        comes: a reader that stops after the first message (as the tick planner does) reads one chunk."""
        yield chunk.message_start_time, chunk.chunk_start_offset, None, None
        buf = self._records(chunk)
        found = []
        pos, end = 0, len(buf)
        while pos < end:
            if end - pos < _RECORD.size:
                raise ReaderError(f"Truncated record in the chunk at offset {chunk.chunk_start_offset}.")
            op, size = _RECORD.unpack_from(buf, pos)
            body, pos = pos + _RECORD.size, pos + _RECORD.size + size
            if pos > end:
                raise ReaderError(f"Record of {size} bytes overruns the chunk at offset {chunk.chunk_start_offset}.")
            if op != _MESSAGE:
                continue
            if size < _MESSAGE_HEAD_SIZE:
                raise ReaderError(f"Invalid message record length {size}.")
            cid, _, log_time = _MESSAGE_HEAD.unpack_from(buf, body)
            if lo <= log_time < hi and cid in wanted:
                found.append((log_time, chunk.chunk_start_offset, wanted[cid], buf[body + _MESSAGE_HEAD_SIZE:pos]))
        found.sort(key=lambda m: m[0])
        yield from found

    def _records(self, chunk: ChunkInfo) -> memoryview:
        """The chunk's uncompressed records, checked against its size and (once per file) its CRC."""
        offset = chunk.chunk_start_offset
        if offset in self._kept:
            self._kept.move_to_end(offset)
            return self._kept[offset]
        if chunk.compression not in DECOMPRESSORS:
            raise ReaderError(f"Unsupported chunk compression {chunk.compression!r}.")
        assert self.bio
        self.bio.seek(offset + 9 + 24)  # opcode, length, start, end, uncompressed size; then the CRC
        head = self.bio.read(4)
        self.bio.seek(offset + 9 + 40 + len(chunk.compression))  # past the compression's name and size
        data = self.bio.read(chunk.compressed_size)
        if len(head) != 4 or len(data) != chunk.compressed_size:
            raise ReaderError(f"Truncated chunk at offset {offset}.")
        raw = DECOMPRESSORS[chunk.compression](data, chunk.uncompressed_size)
        if len(raw) != chunk.uncompressed_size:
            raise ReaderError(f"Chunk size mismatch: expected {chunk.uncompressed_size} bytes, got {len(raw)}.")
        (crc,) = struct.unpack("<I", head)
        if crc and offset not in self._verified:
            if crc32(raw) != crc:
                raise ReaderError("Chunk checksum mismatch.")
            self._verified.add(offset)
        self._kept[offset] = memoryview(raw)
        while len(self._kept) > CHUNKS_KEPT:
            self._kept.popitem(last=False)
        return self._kept[offset]
