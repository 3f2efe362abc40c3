"""The raw messages of one recording, read as far as the recording allows.

rosbags' ``AnyReader`` reads rosbag2 (MCAP, sqlite3) and rosbag1, but refuses an MCAP file whose
summary and footer are missing: a recorder killed mid-drive, a copy cut short. Such a file is read
here record by record with the ``mcap`` package's stream reader up to the damage, so the messages
before the cut are kept and the recording is marked partial (``Recording.damage``). An error in the
middle of any other recording (a corrupt sqlite3 page) ends its messages the same way.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

from direg_core.errors import DiregInputError
from direg_core.io.pointcloud2_encode import default_typestore


class BagError(DiregInputError):
    """A bag that cannot be read or written, or lacks what was asked of it (names the bag)."""


class TopicSummary(NamedTuple):
    """Message type and count of one topic (summed over the reader's bags)."""

    msgtype: str
    msgcount: int


class RawMessage(NamedTuple):
    topic: str
    msgtype: str
    t_bag: int  # ns, the recorder's log time
    raw: Any  # serialised bytes, decoded by ``Recording.deserialize``


class Recording:
    """One open recording: its topics and its messages, read up to the first damage.

    ``damage`` is None while everything read so far was whole, else one line saying where and why
    reading stopped. ``messages`` may be called more than once (each call reads from the start).
    """

    def __init__(self, bag: Path) -> None:
        self.bag = bag
        self.damage: str | None = None
        self.topics: dict[str, TopicSummary] = {}

    def messages(self, topics: set[str]) -> Iterator[RawMessage]:
        raise NotImplementedError

    def deserialize(self, raw: Any, msgtype: str) -> Any:
        raise NotImplementedError

    def close(self) -> None:
        """Release the files (a no-op where nothing stays open)."""

    def _damaged(self, where: str, e: BaseException) -> None:
        if self.damage is None:
            self.damage = f"{where}: {type(e).__name__}: {e}".rstrip(": ")


class _AnyReaderRecording(Recording):
    """Whatever rosbags reads: rosbag2 folders or files (MCAP, sqlite3), rosbag1 files."""

    def __init__(self, bag: Path, reader: Any) -> None:
        super().__init__(bag)
        self.reader = reader
        self.topics = {
            name: TopicSummary(info.msgtype or "", int(info.msgcount))
            for name, info in reader.topics.items()
        }

    def messages(self, topics: set[str]) -> Iterator[RawMessage]:
        conns = [c for c in self.reader.connections if c.topic in topics]
        if not conns:  # rosbags reads every topic when given no connections
            return
        it = self.reader.messages(connections=conns)
        k = 0
        while True:
            try:
                conn, t_bag, raw = next(it)
            except StopIteration:
                return
            except Exception as e:  # noqa: BLE001 - storage plugins raise many types mid-read
                self._damaged(f"reading stopped after {k} messages", e)
                return
            k += 1
            yield RawMessage(conn.topic, conn.msgtype, t_bag, raw)

    def deserialize(self, raw: Any, msgtype: str) -> Any:
        return self.reader.deserialize(raw, msgtype)

    def close(self) -> None:
        self.reader.close()


class _McapStreamRecording(Recording):
    """An MCAP file without a readable summary, streamed record by record up to the damage."""

    def __init__(self, bag: Path, files: list[Path]) -> None:
        super().__init__(bag)
        self.files = files
        self.typestore = default_typestore()
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        for topic, msgtype, _, raw in self._records(None):
            types[topic] = msgtype
            counts[topic] = counts.get(topic, 0) + (raw is not None)
        self.topics = {t: TopicSummary(types[t], counts.get(t, 0)) for t in types}

    def _records(self, topics: set[str] | None) -> Iterator[RawMessage]:
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        k = 0
        for path in self.files:
            schemas: dict[int, str] = {}
            channels: dict[int, tuple[str, str]] = {}
            with open(path, "rb") as f:
                records = StreamReader(f, skip_magic=False, emit_chunks=False).records
                while True:
                    try:
                        rec = next(records)
                    except StopIteration:
                        break
                    except Exception as e:  # noqa: BLE001 - EndOfFile, bad CRCs, bad records
                        self._damaged(f"{path.name}: reading stopped after {k} messages", e)
                        return
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec.name
                    elif isinstance(rec, Channel):
                        channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                        if topics is None:  # the summary pass lists topics without messages too
                            yield RawMessage(rec.topic, channels[rec.id][1], -1, None)
                    elif isinstance(rec, Message) and rec.channel_id in channels:
                        topic, msgtype = channels[rec.channel_id]
                        k += 1
                        if topics is None or topic in topics:
                            yield RawMessage(topic, msgtype, rec.log_time, rec.data)

    def messages(self, topics: set[str]) -> Iterator[RawMessage]:
        if topics:
            yield from self._records(topics)

    def deserialize(self, raw: Any, msgtype: str) -> Any:
        return self.typestore.deserialize_cdr(raw, msgtype)


def _mcap_files(bag: Path) -> list[Path]:
    if bag.is_file():
        return [bag] if bag.suffix == ".mcap" else []
    return sorted(bag.glob("*.mcap"))


def open_recording(bag: Path) -> Recording:
    """Open one recording; an MCAP file rosbags refuses is streamed up to its damage instead.

    Raises ``BagError`` (naming the bag) when nothing of it can be read.
    """
    from rosbags.highlevel import AnyReader, AnyReaderError

    try:
        reader = AnyReader([bag], default_typestore=default_typestore())
        reader.open()
        return _AnyReaderRecording(bag, reader)
    except (AnyReaderError, OSError, ValueError, KeyError) as e:
        first = e
    files = _mcap_files(bag)
    if files:
        try:
            stream = _McapStreamRecording(bag, files)
        except Exception:  # noqa: BLE001 - not MCAP at all: report rosbags' reason
            stream = None
        if stream is not None and stream.topics:
            if stream.damage is None:
                stream.damage = f"unreadable summary ({first})"
            return stream
    raise BagError(f"cannot read bag {bag}: {first}") from None
