"""Reading and writing rosbag2 recordings (sqlite3 and mcap) with the pure-Python ``rosbags``.

Reading goes through :class:`rosbags.highlevel.AnyReader`: a bag whose connections carry
their message definitions (mcap, Jazzy and newer sqlite3) is decoded with those; a bag
without them (Humble's sqlite3) with the pinned :data:`TYPESTORE`. The sensor and stereo
messages this package reads and writes have the same definitions and type hashes on
Humble, Jazzy and Kilted, so one pinned store serves all three (a test checks it).

Every failure a user can cause (a missing path, a corrupt file, an existing output) is a
:class:`BagError` with a one-line message; rosbags', sqlite's and mcap's own exceptions
never leave this module.
"""

from __future__ import annotations

import argparse
import shutil
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Literal

from rosbags.highlevel import AnyReader
from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from acv_core.errors import AcvError
from acv_ros.params import image_topic

if TYPE_CHECKING:
    from typing import Self

__all__ = [
    'IMAGE_TYPES',
    'MESSAGE_TYPES',
    'STORAGES',
    'TYPESTORE',
    'BagError',
    'BagMessage',
    'BagReader',
    'BagWriter',
    'TopicNames',
    'add_topic_arguments',
    'default_typestore',
    'qos_profile',
    'remove_bag',
]

#: The pinned store for bags without embedded definitions and for every bag written here:
#: the distribution of the rclpy this package runs with. ``Stores.LATEST`` is avoided on
#: purpose, it moves with each rosbags release.
TYPESTORE = Stores.ROS2_KILTED

#: Storage plugin names accepted by ``--storage``.
STORAGES: dict[str, StoragePlugin] = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}

#: The message types the stereo tools decode or write.
MESSAGE_TYPES = (
    'sensor_msgs/msg/Image',
    'sensor_msgs/msg/CompressedImage',
    'sensor_msgs/msg/CameraInfo',
    'sensor_msgs/msg/PointCloud2',
    'stereo_msgs/msg/DisparityImage',
)
#: The types an input image topic may have (raw, or image_transport's compressed).
IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')

#: rosbag2 format version written (the newest that rosbags writes, read by Jazzy and later).
BAG_VERSION: Literal[9] = 9

_STORAGE_SUFFIXES = ('.mcap', '.db3')


class BagError(AcvError):
    """A bag is missing, unreadable or corrupt, lacks a topic, or an output already exists."""


@dataclass(frozen=True)
class TopicNames:
    """The four input topics of a stereo recording (stereo_image_proc's names by default)."""

    left: str = '/left/image_rect'
    right: str = '/right/image_rect'
    left_info: str = '/left/camera_info'
    right_info: str = '/right/camera_info'

    @classmethod
    def for_inputs(cls, *, rectify: bool = False, compressed: bool = False) -> TopicNames:
        """The node's default names (``/left/image_raw/compressed`` with both set)."""
        transport = 'compressed' if compressed else 'raw'
        left, right = (f'/{image_topic(side, rectify=rectify, transport=transport)}'
                       for side in ('left', 'right'))
        return cls(left, right)

    @classmethod
    def from_args(cls, args: argparse.Namespace, *, images: tuple[str, str] | None = None
                  ) -> TopicNames:
        """The topics given on the command line; image topics not given are ``images``."""
        left, right = images if images is not None else (cls.left, cls.right)
        return cls(args.left_topic or left, args.right_topic or right, args.left_info_topic,
                   args.right_info_topic)

    def as_tuple(self) -> tuple[str, str, str, str]:
        return (self.left, self.right, self.left_info, self.right_info)


def add_topic_arguments(parser: argparse.ArgumentParser, *, image_default: str = '') -> None:
    """``--left-topic``, ``--right-topic``, ``--left-info-topic``, ``--right-info-topic``.

    The image topics default to None (the command chooses; ``image_default`` says how).
    """
    defaults = TopicNames()
    group = parser.add_argument_group('topics')
    for option, value in (
        ('--left-topic', defaults.left),
        ('--right-topic', defaults.right),
        ('--left-info-topic', defaults.left_info),
        ('--right-info-topic', defaults.right_info),
    ):
        image = option in ('--left-topic', '--right-topic')
        shown = f'{value}{image_default}' if image else value
        group.add_argument(option, default=None if image else value, metavar='TOPIC',
                           help=f'({shown})')


def default_typestore() -> Typestore:
    """The pinned typestore (:data:`TYPESTORE`)."""
    return get_typestore(TYPESTORE)


def qos_profile(*, reliable: bool, depth: int) -> Qos:
    """A rosbags QoS record (stored as a topic's offered QoS) for a volatile keep-last topic."""
    zero = QosTime(sec=0, nsec=0)
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=depth,
        reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
        durability=QosDurability.VOLATILE,
        deadline=zero,
        lifespan=zero,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=zero,
        avoid_ros_namespace_conventions=False,
    )


def _one_line(exc: BaseException) -> str:
    text = ' '.join(str(exc).split())
    return text or type(exc).__name__


@dataclass(frozen=True)
class BagMessage:
    """One stored message: topic, type, log time (ns since the epoch) and serialized CDR."""

    topic: str
    msgtype: str
    log_time_ns: int
    raw: bytes
    connection: Connection


class _Opened:
    """Context-manager protocol over ``open()`` / ``close()``."""

    def open(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class BagReader(_Opened):
    """A read-only rosbag2 (directory, ``.mcap`` or ``.db3`` file), used as a context manager.

    >>> with BagReader('recording') as bag:
    ...     for msg in bag.messages(['/left/image_rect']):
    ...         image = bag.deserialize(msg)
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._reader: AnyReader | None = None

    def open(self) -> None:
        if not self.path.exists():
            raise BagError(f'{self.path}: no such bag')
        if self.path.is_dir() and not (self.path / 'metadata.yaml').exists():
            storage = sorted(p.name for p in self.path.iterdir() if p.suffix in _STORAGE_SUFFIXES)
            hint = f' (open the storage file {storage[0]} directly)' if storage else ''
            raise BagError(f'{self.path}: not a rosbag2 directory, no metadata.yaml{hint}')
        try:
            reader = AnyReader([self.path], default_typestore=default_typestore())
            reader.open()
        except Exception as exc:  # rosbags, apsw, mcap and yaml errors alike
            raise BagError(f'{self.path}: cannot read bag: {_one_line(exc)}') from None
        # A bag where only some connections carry definitions gets the rest from the store.
        known = reader.typestore.fielddefs
        missing = {
            name: fields
            for name, fields in default_typestore().fielddefs.items()
            if name not in known
        }
        if missing:
            reader.typestore.register(missing)
        self._reader = reader

    def close(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            try:
                reader.close()
            except Exception as exc:
                raise BagError(f'{self.path}: error closing bag: {_one_line(exc)}') from None

    @property
    def reader(self) -> AnyReader:
        if self._reader is None:
            raise BagError(f'{self.path}: bag is not open')
        return self._reader

    @property
    def topics(self) -> dict[str, str]:
        """Topic name -> message type, sorted by name."""
        return {
            conn.topic: conn.msgtype
            for conn in sorted(self.reader.connections, key=lambda c: c.topic)
        }

    @property
    def message_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for conn in self.reader.connections:
            counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount
        return counts

    @property
    def message_count(self) -> int:
        return int(self.reader.message_count)

    @property
    def start_time_ns(self) -> int:
        return int(self.reader.start_time)

    @property
    def end_time_ns(self) -> int:
        return int(self.reader.end_time)

    def offered_qos(self, topic: str) -> list[Qos]:
        """The QoS profiles recorded for ``topic`` (possibly empty)."""
        profiles: list[Qos] = []
        for conn in self.reader.connections:
            if conn.topic == topic:
                profiles.extend(getattr(conn.ext, 'offered_qos_profiles', []) or [])
        return profiles

    def describe_topics(self) -> str:
        """``/a (type, N msgs), /b (...)``: for error messages that list what a bag has."""
        counts = self.message_counts
        parts = [f'{t} ({m}, {counts.get(t, 0)} msgs)' for t, m in self.topics.items()]
        return ', '.join(parts) if parts else 'no topics'

    def require_topics(self, wanted: Iterable[str]) -> None:
        """Raise one :class:`BagError` naming every wanted topic that the bag does not have."""
        have = self.topics
        missing = [t for t in wanted if t not in have]
        if missing:
            raise BagError(
                f'{self.path}: missing topic(s) {", ".join(missing)}; '
                f'the bag has: {self.describe_topics()}'
            )

    def messages(self, topics: Sequence[str] | None = None) -> Iterator[BagMessage]:
        """Messages of ``topics`` (all when None) in log-time order.

        A storage error part-way through (a truncated or corrupt file) becomes a
        :class:`BagError` naming the bag and how many messages were read before it.
        """
        reader = self.reader
        connections = [c for c in reader.connections if topics is None or c.topic in topics]
        if topics is not None and not connections:
            return
        stream = reader.messages(connections=connections)
        count = 0
        while True:
            try:
                conn, t_ns, raw = next(stream)
            except StopIteration:
                return
            except Exception as exc:
                raise BagError(
                    f'{self.path}: corrupt bag after {count} messages: {_one_line(exc)}'
                ) from None
            count += 1
            yield BagMessage(conn.topic, conn.msgtype, int(t_ns), bytes(raw), conn)

    def deserialize(self, message: BagMessage) -> Any:
        """Decode one message with the bag's own definitions; :class:`BagError` if malformed."""
        try:
            return self.reader.deserialize(message.raw, message.msgtype)
        except Exception as exc:
            raise BagError(
                f'{message.topic} at {message.log_time_ns} ns: undecodable '
                f'{message.msgtype} ({_one_line(exc)})'
            ) from None


def _looks_like_bag(path: Path) -> bool:
    if path.is_file():
        return path.suffix in _STORAGE_SUFFIXES
    entries = list(path.iterdir())
    if not entries:
        return True
    return all(
        p.is_file() and (p.name in {'metadata.yaml', 'metadata.yaml.tmp'} or p.suffix in (
            *_STORAGE_SUFFIXES, '.db3-shm', '.db3-wal', '.db3-journal', '.zstd'))
        for p in entries
    )


def remove_bag(path: Path) -> None:
    """Delete an existing bag at ``path``; refuse anything that does not look like one."""
    if not path.exists():
        return
    if not _looks_like_bag(path):
        raise BagError(f'{path}: exists and does not look like a rosbag2, not deleting it')
    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink()


class BagWriter(_Opened):
    """A new rosbag2 directory, used as a context manager.

    The bag is closed (index and ``metadata.yaml`` written) however the ``with`` block ends,
    so an interrupted run leaves a valid, readable bag of what was written so far.
    An existing ``path`` is an error unless ``overwrite`` is set.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        storage: str = 'mcap',
        overwrite: bool = False,
        typestore: Typestore | None = None,
    ) -> None:
        self.path = Path(path)
        if storage not in STORAGES:
            raise BagError(f'unknown storage {storage!r}; expected one of {", ".join(STORAGES)}')
        self.storage = storage
        self.overwrite = overwrite
        self.typestore = typestore or default_typestore()
        self._writer: Writer | None = None
        self._connections: dict[str, Connection] = {}
        self.counts: dict[str, int] = {}

    def open(self) -> None:
        if self.path.exists():
            if not self.overwrite:
                raise BagError(f'{self.path}: exists already; pass --overwrite to replace it')
            remove_bag(self.path)
        if not self.path.parent.is_dir():
            raise BagError(f'{self.path}: parent directory {self.path.parent} does not exist')
        try:
            writer = Writer(self.path, version=BAG_VERSION, storage_plugin=STORAGES[self.storage])
            writer.open()
        except Exception as exc:
            raise BagError(f'{self.path}: cannot create bag: {_one_line(exc)}') from None
        self._writer = writer

    def close(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.close()
            except Exception as exc:
                raise BagError(f'{self.path}: cannot finish bag: {_one_line(exc)}') from None

    @property
    def is_open(self) -> bool:
        return self._writer is not None

    @property
    def topics(self) -> dict[str, str]:
        return {topic: conn.msgtype for topic, conn in self._connections.items()}

    def add_topic(self, topic: str, msgtype: str, *, qos: Sequence[Qos] = ()) -> None:
        """Declare ``topic`` (once); its definition and hash come from the typestore."""
        if self._writer is None:
            raise BagError(f'{self.path}: bag is not open')
        if topic in self._connections:
            if self._connections[topic].msgtype != msgtype:
                raise BagError(
                    f'{topic}: already declared as {self._connections[topic].msgtype}, '
                    f'not {msgtype}'
                )
            return
        if msgtype not in self.typestore.fielddefs:
            raise BagError(f'{topic}: message type {msgtype} is unknown to the {TYPESTORE.name} '
                           'typestore')
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=self.typestore, offered_qos_profiles=list(qos)
        )
        self.counts[topic] = 0

    def write_raw(self, topic: str, log_time_ns: int, raw: bytes | memoryview) -> None:
        """Store one serialized (CDR, with its encapsulation header) message."""
        if self._writer is None:
            raise BagError(f'{self.path}: bag is not open')
        try:
            conn = self._connections[topic]
        except KeyError:
            raise BagError(f'{topic}: not declared with add_topic()') from None
        self._writer.write(conn, int(log_time_ns), raw)
        self.counts[topic] += 1

    def serialize(self, message: object, msgtype: str) -> bytes:
        """CDR bytes of a rosbags message object (see :meth:`message_type`)."""
        return bytes(self.typestore.serialize_cdr(message, msgtype))

    def write(self, topic: str, log_time_ns: int, message: object) -> None:
        """Serialize a rosbags message object and store it."""
        msgtype = self._connections[topic].msgtype if topic in self._connections else None
        if msgtype is None:
            raise BagError(f'{topic}: not declared with add_topic()')
        self.write_raw(topic, log_time_ns, self.serialize(message, msgtype))

    def message_type(self, msgtype: str) -> Any:
        """The rosbags dataclass for ``msgtype`` (to build messages to :meth:`write`)."""
        return self.typestore.types[msgtype]
