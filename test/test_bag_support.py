"""A deterministic fake matcher, Humble-era bags and readers for the bag tool tests.

Imported by the other test modules (pytest puts this folder on ``sys.path``); it holds no tests.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from acv_core.inference.session import StereoResult
from acv_ros import params as node_params
from acv_ros.bag.io import BagReader, TopicNames
from acv_ros.bag.process import build_pipeline
from acv_ros.bag.sample import SampleCamera, camera_info_message, image_message

NS = 1_000_000_000

# The QoS string a Humble recorder stores per topic (best effort sensor data).
HUMBLE_QOS = (
    '- history: 3\n  depth: 0\n  reliability: 2\n  durability: 2\n  deadline:\n'
    '    sec: 2147483647\n    nsec: 4294967295\n  lifespan:\n    sec: 2147483647\n'
    '    nsec: 4294967295\n  liveliness: 1\n  liveliness_lease_duration:\n'
    '    sec: 2147483647\n    nsec: 4294967295\n  avoid_ros_namespace_conventions: false'
)


class FakeMatcher:
    """A deterministic stand-in for StereoMatcher: disparity from the left image's content."""

    variant = 'fake'
    device = 'cpu'
    precision = 'fp32'

    def __init__(self) -> None:
        self.calls: list[tuple[tuple[int, ...], str]] = []

    def match(self, left: np.ndarray, right: np.ndarray, *, color_order: str = 'rgb',
              max_disparity_px: int | None = None, input_scale: float | None = None
              ) -> StereoResult:
        self.calls.append((left.shape, color_order))
        grey = left.astype(np.float32)
        if grey.ndim == 3:
            grey = grey.mean(axis=2)
        if left.dtype == np.uint16:
            grey /= 257.0
        disparity = (2.0 + grey / 32.0).astype(np.float32)
        confidence = (grey / 255.0).astype(np.float32)
        max_disp = float(max_disparity_px or 192)
        return StereoResult(disparity, confidence, disparity <= max_disp, max_disp, max_disp, 1.0)


def fake_pipeline(**overrides: Any) -> Any:
    values = node_params.defaults()
    values.update(overrides)
    return build_pipeline(values, matcher=FakeMatcher())


def read_topic(path: Path, topic: str) -> list[tuple[int, Any, bytes]]:
    """(log time, decoded message, raw CDR) of every message on ``topic``."""
    with BagReader(path) as bag:
        return [(m.log_time_ns, bag.deserialize(m), m.raw) for m in bag.messages([topic])]


def stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * NS + int(msg.header.stamp.nanosec)


def stereo_messages(ts: Any, frames: int, *, size: tuple[int, int] = (48, 40),
                    encoding: str = 'rgb8', seed: int = 0, start_ns: int = 100 * NS,
                    period_ns: int = NS // 10) -> list[tuple[str, int, Any, str]]:
    """``(side, log time, message, type)`` of random stereo frames, camera_info first."""
    rng = np.random.default_rng(seed)
    width, height = size
    camera = SampleCamera.for_size(width, height)
    out: list[tuple[str, int, Any, str]] = []
    channels = 1 if encoding.startswith('mono') else 3
    for i in range(frames):
        stamp = start_ns + i * period_ns
        left = rng.integers(0, 256, (height, width, channels), dtype=np.uint8)
        right = np.roll(left, -3, axis=1)
        if channels == 1:
            left, right = left[:, :, 0], right[:, :, 0]
        out += [
            ('left_info', stamp + 1000, camera_info_message(ts, camera, 'left', stamp),
             'sensor_msgs/msg/CameraInfo'),
            ('right_info', stamp + 2000, camera_info_message(ts, camera, 'right', stamp),
             'sensor_msgs/msg/CameraInfo'),
            ('left', stamp + 3000, image_message(ts, left, encoding, stamp, 'left'),
             'sensor_msgs/msg/Image'),
            ('right', stamp + 4000, image_message(ts, right, encoding, stamp, 'right'),
             'sensor_msgs/msg/Image'),
        ]
    return out


def write_humble_sqlite_bag(path: Path, messages: Sequence[tuple[str, int, bytes, str]]) -> None:
    """A bag as Humble's rosbag2 writes it: sqlite3 schema 3, metadata version 5, no
    message definitions or type hashes. ``messages``: (topic, log time, CDR, type)."""
    path.mkdir()
    db_name = f'{path.name}_0.db3'
    topics: dict[str, tuple[int, str]] = {}
    for topic, _t, _raw, msgtype in messages:
        topics.setdefault(topic, (len(topics) + 1, msgtype))
    with sqlite3.connect(path / db_name) as db:
        db.executescript(
            'CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);'
            'INSERT INTO schema VALUES (3, "humble");'
            'CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,'
            ' serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);'
            'CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,'
            ' timestamp INTEGER NOT NULL, data BLOB NOT NULL);'
            'CREATE INDEX timestamp_idx ON messages (timestamp ASC);'
        )
        for topic, (topic_id, msgtype) in topics.items():
            db.execute('INSERT INTO topics VALUES (?, ?, ?, ?, ?)',
                       (topic_id, topic, msgtype, 'cdr', HUMBLE_QOS))
        for topic, t_ns, raw, _msgtype in messages:
            db.execute('INSERT INTO messages (topic_id, timestamp, data) VALUES (?, ?, ?)',
                       (topics[topic][0], t_ns, raw))
    times = [t for _topic, t, _raw, _type in messages]
    start, duration = min(times), max(times) - min(times)
    counts = {topic: sum(1 for m in messages if m[0] == topic) for topic in topics}
    qos_lines = HUMBLE_QOS.replace('\n', '\\n')
    topic_yaml = ''.join(
        f'    - topic_metadata:\n        name: {topic}\n        type: {msgtype}\n'
        f'        serialization_format: cdr\n        offered_qos_profiles: "{qos_lines}"\n'
        f'      message_count: {counts[topic]}\n'
        for topic, (_id, msgtype) in topics.items()
    )
    (path / 'metadata.yaml').write_text(
        'rosbag2_bagfile_information:\n'
        '  version: 5\n'
        '  storage_identifier: sqlite3\n'
        f'  duration:\n    nanoseconds: {duration}\n'
        f'  starting_time:\n    nanoseconds_since_epoch: {start}\n'
        f'  message_count: {len(messages)}\n'
        f'  topics_with_message_count:\n{topic_yaml}'
        '  compression_format: ""\n'
        '  compression_mode: ""\n'
        f'  relative_file_paths:\n    - {db_name}\n'
        f'  files:\n    - path: {db_name}\n      starting_time:\n'
        f'        nanoseconds_since_epoch: {start}\n'
        f'      duration:\n        nanoseconds: {duration}\n'
        f'      message_count: {len(messages)}\n'
    )


def humble_stereo_bag(path: Path, topics: TopicNames, frames: int, **kwargs: Any) -> list[Any]:
    """A Humble sqlite3 stereo bag on ``topics``; returns the left image messages."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    names = {'left': topics.left, 'right': topics.right, 'left_info': topics.left_info,
             'right_info': topics.right_info}
    rows = stereo_messages(ts, frames, **kwargs)
    write_humble_sqlite_bag(path, [
        (names[side], t, bytes(ts.serialize_cdr(msg, msgtype)), msgtype)
        for side, t, msg, msgtype in rows
    ])
    return [msg for side, _t, msg, _type in rows if side == 'left']


@pytest.fixture
def keep_torch_threads() -> Iterator[None]:
    """Restore PyTorch's process-wide thread count after a test that sets it (threads=1)."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)
