"""Reading what is complete of a damaged MCAP log, and rewriting it as a whole one.

A log whose writer was killed has no summary (no chunk index, no footer): the seeking readers
(``mcap.reader.make_reader`` on a file, rosbags' ``AnyReader``) cannot open it. Its chunks are
whole up to the last flush (see :class:`echomark.ros2.McapLog`), so it is read from the start,
record by record: every chunk that is complete and passes its CRC is kept, and reading stops at
the first record that is cut or damaged. :func:`repair_mcap` writes those records to a new MCAP
with its summary and indexes.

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
    ``problem``: why reading stopped before the end (None: the log is whole, footer included);
    ``footer``: whether the footer was reached (the writer closed the log).
    """

    size: int
    end: int = 0
    problem: str | None = None
    footer: bool = False
    messages: dict = field(default_factory=dict)

    @property
    def lost_bytes(self) -> int:
        return self.size - self.end


def open_log(path):
    """Open an MCAP file for reading: ``(file, size)``, refused with a reason if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", "give an .mcap log written by `echomark stream --mcap`", str(path))
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise InputError(f"cannot read the log: {exc.strerror}", "check its permissions", str(path)) from None
    if fh.read(8) != MAGIC:
        fh.close()
        raise InputError("not an MCAP file (no MCAP magic at its start)", "give an .mcap log", str(path))
    fh.seek(0)
    return fh, os.fstat(fh.fileno()).st_size


def scan_records(fh, state: ScanState):
    """The complete records of an open log, in file order (a generator), chunks opened.

    Yields ``mcap.records`` objects (Header, Schema, Channel, Message, Metadata, Attachment, ...);
    a chunk's records come out only once the whole chunk was read and its CRC checked. Reading
    stops at the first cut or damaged record; ``state`` then says where and why.
    """
    from mcap.records import Channel, Chunk, Footer, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    # a record can be no longer than the file: a damaged length field is refused at once
    reader = StreamReader(fh, emit_chunks=True, record_size_limit=max(state.size, 1))
    records = reader.records
    channels = {}
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except Exception as exc:  # noqa: BLE001 - any failure to parse a record is the file's damage
            state.problem = _why(exc, fh, state)
            return
        if isinstance(record, Chunk):
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except Exception as exc:  # noqa: BLE001 - a chunk that does not decompress or check is damaged
                state.problem = f"a damaged chunk at byte {state.end:,} ({_describe(exc)})"
                return
        else:
            inner = [record]
        if isinstance(record, Footer):
            state.footer = True
        # the footer's closing magic is read on the next step; the offset counts what is whole
        state.end = fh.tell()
        for r in inner:
            if isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Message):
                topic = channels[r.channel_id].topic if r.channel_id in channels else f"channel {r.channel_id}"
                state.messages[topic] = state.messages.get(topic, 0) + 1
            yield r
        if state.footer:
            try:
                next(records)  # reads the closing magic
            except StopIteration:
                state.end = state.size
            except Exception as exc:  # noqa: BLE001
                state.problem = _why(exc, fh, state)
            return


def _describe(exc) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text[:80]}" if text else type(exc).__name__


def _why(exc, fh, state) -> str:
    from mcap.exceptions import EndOfFile

    if state.end >= state.size:
        return "it stops after a whole record, with no summary: its writer did not close it (killed?)"
    if isinstance(exc, (EndOfFile, EOFError)) or fh.tell() >= state.size:
        return "its last record is cut short: its writer was killed or the file was cut"
    return f"a damaged record at byte {state.end:,} ({_describe(exc)})"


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
        ``messages`` (topic -> messages recovered), ``messages_total``, ``size`` (bytes of
        ``src``), ``bytes_read`` (up to the last complete record), ``bytes_lost``, ``complete``
        (``src`` was closed by its writer), ``problem`` (why ``src`` ends early, or None) and
        ``out``.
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
                schema_ids, channel_ids = {0: 0}, {}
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
                    elif isinstance(r, Message) and r.channel_id in channel_ids:
                        writer.add_message(channel_ids[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence)
                    elif isinstance(r, Metadata):
                        writer.add_metadata(r.name, r.metadata)
                    elif isinstance(r, Attachment):
                        writer.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
                if writer is None:
                    raise InputError("the log ends before its header: nothing in it can be recovered",
                                     "re-record it", str(src))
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
    return {"source": str(src), "out": str(dst), "messages": dict(state.messages),
            "messages_total": sum(state.messages.values()), "size": size, "bytes_read": state.end,
            "bytes_lost": state.lost_bytes, "complete": state.footer and state.problem is None,
            "problem": state.problem}
