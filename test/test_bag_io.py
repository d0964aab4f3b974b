"""Bag reading and writing: storages, typestores, refusals and corrupt files."""

from __future__ import annotations

import pytest
from rosbags.typesys import Stores, get_typestore

from acv_ros.bag.io import MESSAGE_TYPES, BagError, BagReader, BagWriter, remove_bag

STRING = 'std_msgs/msg/String'


def _write_strings(path, storage, count=5):
    with BagWriter(path, storage=storage) as writer:
        writer.add_topic('/chatter', STRING)
        msg_cls = writer.message_type(STRING)
        for i in range(count):
            writer.write('/chatter', 1_000 + i, msg_cls(data=f'message {i}'))
    return path


@pytest.mark.parametrize('msgtype', MESSAGE_TYPES)
def test_message_definitions_agree_across_humble_jazzy_kilted(msgtype):
    # One pinned store can read and write for all three distributions.
    stores = [get_typestore(s) for s in (Stores.ROS2_HUMBLE, Stores.ROS2_JAZZY,
                                        Stores.ROS2_KILTED)]
    assert len({s.hash_rihs01(msgtype) for s in stores}) == 1
    assert len({s.generate_msgdef(msgtype, ros_version=2)[0] for s in stores}) == 1


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_round_trip_in_both_storages(tmp_path, storage):
    path = _write_strings(tmp_path / 'bag', storage)
    suffix = '.mcap' if storage == 'mcap' else '.db3'
    assert [p.suffix for p in path.iterdir() if p.name != 'metadata.yaml'] == [suffix]
    with BagReader(path) as bag:
        assert bag.topics == {'/chatter': STRING}
        assert bag.message_counts == {'/chatter': 5}
        messages = list(bag.messages())
        assert [m.log_time_ns for m in messages] == [1000, 1001, 1002, 1003, 1004]
        assert [bag.deserialize(m).data for m in messages] == [f'message {i}' for i in range(5)]
        # Written bags carry their definitions (so any reader can decode them).
        assert all(m.connection.msgdef.data for m in messages)


def test_storage_file_opens_directly(tmp_path):
    path = _write_strings(tmp_path / 'bag', 'mcap')
    with BagReader(path / 'bag.mcap') as bag:
        assert bag.message_count == 5


def test_existing_output_is_refused_unless_overwrite(tmp_path):
    path = _write_strings(tmp_path / 'bag', 'mcap', count=2)
    with pytest.raises(BagError, match='exists already; pass --overwrite'):
        BagWriter(path).open()
    with BagWriter(path, overwrite=True) as writer:
        writer.add_topic('/other', STRING)
    with BagReader(path) as bag:
        assert bag.topics == {'/other': STRING}


def test_overwrite_never_deletes_something_that_is_not_a_bag(tmp_path):
    precious = tmp_path / 'home'
    precious.mkdir()
    (precious / 'notes.txt').write_text('keep me')
    with pytest.raises(BagError, match='does not look like a rosbag2'):
        BagWriter(precious, overwrite=True).open()
    assert (precious / 'notes.txt').read_text() == 'keep me'
    with pytest.raises(BagError, match='does not look like a rosbag2'):
        remove_bag(precious / 'notes.txt')


def test_unknown_storage_and_missing_parent(tmp_path):
    with pytest.raises(BagError, match='unknown storage'):
        BagWriter(tmp_path / 'x', storage='rosbag1')
    with pytest.raises(BagError, match='parent directory'):
        BagWriter(tmp_path / 'no' / 'such' / 'bag').open()


def test_unknown_message_type_is_refused(tmp_path):
    with BagWriter(tmp_path / 'bag') as writer, pytest.raises(BagError, match='unknown'):
        writer.add_topic('/x', 'my_msgs/msg/Nothing')


@pytest.mark.parametrize(
    ('make', 'match'),
    [
        (lambda p: None, 'no such bag'),
        (lambda p: p.mkdir(), 'not a rosbag2 directory'),
        (lambda p: (p.mkdir(), (p / 'metadata.yaml').write_text(': : [')), 'cannot read bag'),
        (lambda p: (p.mkdir(), (p / 'metadata.yaml').write_text('a: 1\n')), 'cannot read bag'),
    ],
    ids=['missing', 'empty-dir', 'bad-yaml', 'wrong-yaml'],
)
def test_unreadable_bags_raise_one_bag_error(tmp_path, make, match):
    path = tmp_path / 'bag'
    make(path)
    with pytest.raises(BagError, match=match) as info:
        BagReader(path).open()
    assert '\n' not in str(info.value)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
@pytest.mark.parametrize('damage', ['truncate', 'garbage'])
def test_corrupt_storage_files_raise_bag_error(tmp_path, storage, damage):
    path = _write_strings(tmp_path / 'bag', storage, count=50)
    (data_file,) = (p for p in path.iterdir() if p.name != 'metadata.yaml')
    blob = data_file.read_bytes()
    if damage == 'truncate':
        data_file.write_bytes(blob[: len(blob) // 2])
    else:
        data_file.write_bytes(blob[:64] + bytes(range(256)) * 8 + blob[64 + 2048:])
    with pytest.raises(BagError) as info, BagReader(path) as bag:
        for message in bag.messages():
            bag.deserialize(message)
    assert str(path) in str(info.value)


def test_require_topics_lists_what_the_bag_has(tmp_path):
    path = _write_strings(tmp_path / 'bag', 'mcap', count=3)
    with BagReader(path) as bag, pytest.raises(BagError) as info:
        bag.require_topics(['/left', '/chatter', '/right'])
    text = str(info.value)
    assert 'missing topic(s) /left, /right' in text
    assert '/chatter (std_msgs/msg/String, 3 msgs)' in text
