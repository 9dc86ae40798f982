"""Reading what is complete of a damaged MCAP log, and rewriting it as a whole one.

A log whose writer was killed has no summary (no chunk index, no footer): the seeking readers
(``mcap.reader.make_reader`` on a file, rosbags' ``AnyReader``) cannot open it. Its chunks are
whole up to the last flush (see :class:`echomark.ros2.McapLog`), so it is read from the start,
record by record: every chunk that is complete and passes its CRC is kept. A damaged record (its
CRC fails, or its opcode or length is nonsense) is skipped, and reading goes on at the next chunk
that is whole and checks; it stops where nothing valid follows (a log cut short).
:func:`repair_mcap` writes those records to a new MCAP with its summary and indexes.

>>> import tempfile, numpy as np
>>> from pathlib import Path
>>> from echomark.ros2 import McapLog
>>> d = Path(tempfile.mkdtemp())
>>> with McapLog(d / "log.mcap", raw=True) as log:
...     log.write_raw(np.arange(32768, dtype=np.uint32), index=0, stamp_s=10.0)
>>> data = (d / "log.mcap").read_bytes()
>>> _ = (d / "killed.mcap").write_bytes(data[:-200])  # no summary: as if its writer was killed
>>> report = repair_mcap(d / "killed.mcap", d / "fixed.mcap")
>>> report["messages"], report["complete"]
({'/echomark/raw': 1}, False)
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError

MAGIC = b"\x89MCAP0\r\n"


@dataclass
class ScanState:
    """Where a sequential read of a log got to.

    ``end``: the byte offset just past the last complete record; ``size``: the file's size;
    ``problem``: why reading stopped before the end (None: it reached the footer, or the end of
    a log with no summary); ``footer``: whether the footer was reached (the writer closed the
    log); ``skipped``: the damaged stretches read past, ``(start, stop, why)`` byte ranges;
    ``orphans``: messages of channels defined only in a damaged stretch (not recoverable).
    """

    size: int
    end: int = 0
    problem: str | None = None
    footer: bool = False
    messages: dict = field(default_factory=dict)
    skipped: list = field(default_factory=list)
    orphans: int = 0

    @property
    def lost_bytes(self) -> int:
        """Bytes lost at the end (after the last complete record)."""
        return self.size - self.end

    @property
    def skipped_bytes(self) -> int:
        return sum(stop - start for start, stop, _ in self.skipped)

    @property
    def read_bytes(self) -> int:
        """Bytes of the complete records kept."""
        return self.end - self.skipped_bytes

    def skipped_text(self) -> str | None:
        """Where the damaged stretches skipped were, in words (None: none)."""
        if not self.skipped:
            return None
        where = ", ".join(f"bytes {a:,}..{b:,} ({why})" for a, b, why in self.skipped[:3])
        more = f" and {len(self.skipped) - 3} more" if len(self.skipped) > 3 else ""
        return (f"{len(self.skipped)} damaged stretch(es), {self.skipped_bytes:,} bytes, skipped: {where}{more}; "
                "reading went on at the next valid chunk")

    def damage(self) -> str | None:
        """One sentence: what was skipped in the middle and why reading stopped (None: nothing)."""
        parts = [self.skipped_text()]
        if self.orphans:
            parts.append(f"{self.orphans} message(s) of channels defined only in a damaged stretch are lost")
        parts.append(self.problem)
        return "; ".join(p for p in parts if p) or None


def open_log(path):
    """Open an MCAP file for reading: ``(file, size)``, refused with a reason if it is not one."""
    path = Path(path)
    if not path.exists():
        raise InputError("no such file", "give an .mcap log written by `echomark stream --mcap`", str(path))
    if not path.is_file():  # a pipe, folder or device: the reader needs to seek and know the size
        raise InputError("not a regular file", "give an .mcap log file (save what a pipe gives to a file first)",
                         str(path))
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise InputError(f"cannot read the log: {exc.strerror}", "check its permissions", str(path)) from None
    if fh.read(8) != MAGIC:
        fh.close()
        raise InputError("not an MCAP file (no MCAP magic at its start)", "give an .mcap log", str(path))
    fh.seek(0)
    return fh, os.fstat(fh.fileno()).st_size


_CHUNK = 0x06
_FOOTER_LEN = 1 + 8 + 20  # opcode, length, summary_start + summary_offset_start + summary_crc


def _parse(op: int, body: bytes):
    """One top-level record from its body (None: an opcode this reader skips)."""
    from io import BytesIO

    from mcap import records as rec
    from mcap.data_stream import ReadDataStream
    from mcap.exceptions import EndOfFile

    class Strict(ReadDataStream):  # mcap's stream returns short reads as they are: a damaged field must fail
        def read(self, length: int) -> bytes:
            data = super().read(length)
            if len(data) < length:
                raise EndOfFile()
            return data

    kinds = {0x01: rec.Header, 0x02: rec.Footer, 0x03: rec.Schema, 0x04: rec.Channel, 0x06: rec.Chunk,
             0x07: rec.MessageIndex, 0x08: rec.ChunkIndex, 0x09: rec.Attachment, 0x0A: rec.AttachmentIndex,
             0x0B: rec.Statistics, 0x0C: rec.Metadata, 0x0D: rec.MetadataIndex, 0x0E: rec.SummaryOffset,
             0x0F: rec.DataEnd}
    stream = Strict(BytesIO(body))
    if op == 0x05:
        return rec.Message.read(stream, len(body))
    kind = kinds.get(op)
    return None if kind is None else kind.read(stream)


def _decode(op: int, body: bytes):
    """``(record, records inside it)``; raises where the record is damaged (a chunk's CRC included)."""
    from mcap.records import Chunk
    from mcap.stream_reader import breakup_chunk

    record = _parse(op, body)
    if isinstance(record, Chunk):
        return record, breakup_chunk(record, validate_crc=True)
    return record, [] if record is None else [record]


def _next_chunk(mm, start: int, size: int):
    """The offset of the next chunk record at or after ``start`` that is whole and checks (None: none).

    A candidate must have the chunk opcode, a length that fits the file and agrees with its own
    fields, a known compression and a CRC (a chunk without one could be any bytes) that matches.
    """
    q = start
    while True:
        q = mm.find(b"\x06", q, size - 8)
        if q < 0:
            return None
        length = int.from_bytes(mm[q + 1:q + 9], "little")
        if 36 <= length <= size - q - 9:
            head = mm[q + 9:q + 45]
            crc, clen = int.from_bytes(head[24:28], "little"), int.from_bytes(head[28:32], "little")
            if crc and clen <= 4 and 36 + clen <= length:
                compression = mm[q + 41:q + 41 + clen]
                dlen = int.from_bytes(mm[q + 41 + clen:q + 49 + clen], "little")
                if compression in (b"", b"zstd", b"lz4") and 8 + 8 + 8 + 4 + 4 + clen + 8 + dlen == length:
                    try:
                        _decode(_CHUNK, mm[q + 9:q + 9 + length])
                        return q
                    except Exception:  # noqa: BLE001 - not a chunk after all: look further
                        pass
        q += 1


def _summary_definitions(mm, size: int) -> list:
    """The schemas and channels of an intact summary (a closed log), [] if there is none.

    They let the messages after a damaged first chunk, where a log defines its channels, keep them.
    """
    from mcap.records import Channel, Footer, Schema

    at = size - 8 - _FOOTER_LEN
    if at < 8 or mm[size - 8:size] != MAGIC or mm[at] != 0x02:
        return []
    try:
        footer = _parse(0x02, mm[at + 9:at + _FOOTER_LEN])
        pos, out = footer.summary_start, []
        if not (isinstance(footer, Footer) and 8 < pos <= at):
            return []
        while pos + 9 <= at:
            op, length = mm[pos], int.from_bytes(mm[pos + 1:pos + 9], "little")
            if length > at - pos - 9:
                break
            if op in (0x03, 0x04):
                record = _parse(op, mm[pos + 9:pos + 9 + length])
                if isinstance(record, (Schema, Channel)):
                    out.append(record)
            pos += 9 + length
        return out
    except Exception:  # noqa: BLE001 - a damaged summary: the log's own records are all there is
        return []


def scan_records(fh, state: ScanState):
    """The complete records of an open log, in file order (a generator), chunks opened.

    Yields ``mcap.records`` objects (Header, Schema, Channel, Message, Metadata, Attachment, ...);
    a chunk's records come out only once the whole chunk was read and its CRC checked. A damaged
    record (its CRC fails, it does not decode, or its opcode or length is nonsense) is skipped:
    reading goes on at the next chunk that is whole and checks, and ``state.skipped`` says what
    was skipped. Reading stops where nothing valid follows; ``state`` then says where and why.
    The schemas and channels of an intact summary come right after the header, so that messages
    after a damaged stretch keep their channels.
    """
    import mmap

    with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        yield from _scan(mm, state)


def _scan(mm, state: ScanState):
    from mcap.records import Channel, Footer, Header, Message

    size, pos = state.size, len(MAGIC)
    state.end = pos
    channels = {}
    while pos < size:
        why, cut = None, False
        if size - pos < 9:
            why, cut = "cut", True
        else:
            op, length = mm[pos], int.from_bytes(mm[pos + 1:pos + 9], "little")
            if op == 0:
                why = "opcode 0 is no record"
            elif length > size - pos - 9:
                # past the end: the last record cut short, or a damaged length if anything valid follows;
                # no record of echomark's comes near 4 GiB
                why, cut = f"its length, {length:,}, runs past the end of the file", length < 2**32
        if why is None:
            try:
                record, inner = _decode(op, mm[pos + 9:pos + 9 + length])
            except Exception as exc:  # noqa: BLE001 - any failure to decode a record is the file's damage
                why = _describe(exc)
        if why is not None:
            nxt = _next_chunk(mm, pos + 1, size)
            if nxt is None:
                state.problem = (f"its last record, at byte {pos:,}, is cut short: its writer was killed or the "
                                 f"file was cut" if cut else
                                 f"a damaged record at byte {pos:,} ({why}), with no valid chunk after it")
                return
            state.skipped.append((pos, nxt, why))
            pos = state.end = nxt
            continue
        pos = state.end = pos + 9 + length
        if isinstance(record, Footer):
            state.footer = True
            if mm[pos:pos + 8] == MAGIC and pos + 8 == size:
                state.end = size
            else:
                state.problem = f"the footer at byte {pos - 9 - length:,} is not followed by the closing magic"
            return
        for r in inner:
            if isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Message):
                if r.channel_id not in channels:
                    state.orphans += 1
                    continue
                topic = channels[r.channel_id].topic
                state.messages[topic] = state.messages.get(topic, 0) + 1
            yield r
        if isinstance(record, Header):
            for r in _summary_definitions(mm, size):
                if isinstance(r, Channel):
                    channels[r.id] = r
                yield r
    if not state.footer:
        state.problem = "it stops after a whole record, with no summary: its writer did not close it (killed?)"


def _describe(exc) -> str:
    from mcap.stream_reader import CRCValidationError

    if isinstance(exc, CRCValidationError):
        return "its CRC fails"
    text = str(exc)
    return f"{type(exc).__name__}: {text[:80]}" if text else type(exc).__name__


def repair_mcap(src, dst, *, compression: str = "zstd", overwrite: bool = False) -> dict:
    """Rewrite the complete part of a damaged or unfinished MCAP log as a whole one.

    Every complete record of ``src`` (see :func:`scan_records`) is written to ``dst``, with the
    summary, chunk and message indexes the seeking readers need. ``dst`` appears only when it is
    complete; an existing ``dst`` is refused unless ``overwrite``, and ``dst`` naming ``src``
    always is.

    Parameters
    ----------
    src : the damaged ``.mcap``
    dst : the new ``.mcap`` (must not exist)
    compression : "zstd", "lz4" or "none" (the chunks are compressed anew)
    overwrite : bool, default False
        Replace an existing ``dst`` (never ``src``).

    Returns
    -------
    dict
        ``messages`` (topic -> messages written to ``dst``), ``messages_total``, ``size`` (bytes
        of ``src``), ``bytes_read`` (of the complete records kept), ``bytes_lost`` (after the
        last complete record), ``bytes_skipped`` and ``skipped`` (the damaged stretches read
        past: ``start``, ``stop``, ``why``), ``messages_orphaned`` (messages whose channel was
        defined only in a damaged stretch), ``complete`` (``src`` was closed by its writer and
        is undamaged), ``problem`` (what is wrong with ``src``, or None) and ``out``.

    Raises
    ------
    InputError
        ``src`` is not a regular MCAP file, or not one message of it can be recovered.
    """
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    if compression not in kinds:
        raise InputError(f"compression {compression!r} is not one of {sorted(kinds)}", "use zstd (the default)")
    src, dst = Path(src), Path(dst)
    fh, size = open_log(src)
    try:
        if dst.exists() and os.path.samefile(src, dst):
            raise InputError("that is the log being repaired", "give --out a new file name; the damaged log is "
                             "never written over", str(dst))
        if (dst.exists() or dst.is_symlink()) and not overwrite:
            raise InputError("the output exists already", "give --out a new file name",
                             str(dst))
        if not dst.parent.is_dir():
            raise InputError("its folder does not exist", "create the folder or give another --out", str(dst))
        state = ScanState(size=size)
        tmp = dst.with_name(f".{dst.name}.{os.getpid()}.partial")
        try:
            with open(tmp, "wb") as out:
                writer = None
                schema_ids, channel_ids, topics, written = {0: 0}, {}, {}, {}
                for r in scan_records(fh, state):
                    if isinstance(r, Header):
                        writer = Writer(out, compression=kinds[compression])
                        writer.start(profile=r.profile, library=r.library)
                    elif writer is None:
                        continue  # the header is the first record of any MCAP: nothing before it
                    elif isinstance(r, Schema) and r.id not in schema_ids:
                        schema_ids[r.id] = writer.register_schema(r.name, r.encoding, r.data)
                    elif isinstance(r, Channel) and r.id not in channel_ids and r.schema_id in schema_ids:
                        channel_ids[r.id] = writer.register_channel(r.topic, r.message_encoding,
                                                                    schema_ids[r.schema_id], r.metadata)
                        topics[r.id] = r.topic
                    elif isinstance(r, Message) and r.channel_id in channel_ids:
                        writer.add_message(channel_ids[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence)
                        topic = topics[r.channel_id]
                        written[topic] = written.get(topic, 0) + 1
                    elif isinstance(r, Metadata):
                        writer.add_metadata(r.name, r.metadata)
                    elif isinstance(r, Attachment):
                        writer.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
                if writer is None or not written:
                    # an empty output would pass for a repaired log
                    where = "ends before its header" if writer is None else "holds no complete message"
                    damage = state.damage() if state.skipped or state.orphans or state.end < size else None
                    raise InputError(f"the log {where}: nothing in it can be recovered"
                                     + (f" ({damage})" if damage else ""), "re-record it", str(src))
                writer.finish()
                out.flush()
                os.fsync(out.fileno())
            if overwrite:
                os.replace(tmp, dst)
            else:
                try:  # a hard link appears at once, whole, and never replaces a file made meanwhile
                    os.link(tmp, dst)
                except FileExistsError:
                    raise InputError("the output exists already", "give --out a new file name", str(dst)) from None
                except OSError:  # a file system without hard links
                    if dst.exists():
                        raise InputError("the output exists already", "give --out a new file name",
                                         str(dst)) from None
                    os.replace(tmp, dst)
        except OSError as exc:
            raise InputError(f"cannot write the repaired log: {exc.strerror or exc}",
                             "check the folder is writable and has room", str(dst)) from None
        finally:
            tmp.unlink(missing_ok=True)
    finally:
        fh.close()
    return {"source": str(src), "out": str(dst), "messages": written, "messages_total": sum(written.values()),
            "size": size, "bytes_read": state.read_bytes, "bytes_lost": state.lost_bytes,
            "bytes_skipped": state.skipped_bytes,
            "skipped": [{"start": a, "stop": b, "why": why} for a, b, why in state.skipped],
            "messages_orphaned": state.orphans,
            "complete": state.footer and state.problem is None and not state.skipped, "problem": state.damage()}
