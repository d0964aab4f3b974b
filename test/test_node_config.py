"""The shipped configuration: parameter YAML, launch file, Fast DDS profile, descriptors."""

from __future__ import annotations

import ast
import importlib.util
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, ClassVar

import pytest
import yaml
from test_node_support import REPO, RampMatcher, random_domain_id, ros_env

from acv_ros import params

CONFIG = REPO / 'config' / 'stereo_node.yaml'
LAUNCH = REPO / 'launch' / 'stereo_node.launch.py'
PROFILE = REPO / 'config' / 'fastdds_shm.xml'
SHM_SEGMENT_BYTES = 32 * 1024 * 1024


def test_yaml_lists_every_parameter_with_its_default() -> None:
    data = yaml.safe_load(CONFIG.read_text())
    values = data['/**']['ros__parameters']
    assert values == params.defaults()
    for name, value in values.items():
        assert type(value) is type(params.spec(name).default), name


def test_parameter_table_is_consistent() -> None:
    assert params.validate(params.defaults()) is None
    runtime = {p.name for p in params.PARAMETERS if not p.read_only}
    assert runtime == {
        'max_disparity', 'min_disparity', 'input_scale', 'confidence_threshold',
        'publish_confidence', 'publish_depth', 'publish_points', 'points_max_depth',
    }
    for p in params.PARAMETERS:
        assert p.description.endswith('.'), p.name
        if p.int_range is not None:
            assert p.int_range[0] <= p.default <= p.int_range[1]
        if p.float_range is not None:
            assert p.float_range[0] <= p.default <= p.float_range[1]


@pytest.mark.parametrize(
    ('changes', 'words'),
    [
        ({'max_disparity': 0}, 'an integer in [1, 512]'),
        ({'max_disparity': -3}, 'an integer in [1, 512]'),
        ({'max_disparity': 513}, 'an integer in [1, 512]'),
        ({'max_disparity': 96.0}, 'got float'),
        ({'max_disparity': True}, 'got bool'),
        ({'max_disparity': '96'}, 'got str'),
        ({'min_disparity': 192}, 'must be less than max_disparity'),
        ({'input_scale': float('nan')}, 'a double in [0.1, 2]'),
        ({'confidence_threshold': -0.1}, 'a double in [0, 1]'),
        ({'model': 'psmnet'}, "one of 'acvnet_fast', 'acvnet'"),
        ({'precision': 'int8'}, "one of 'auto', 'fp32', 'bf16', 'fp16'"),
        ({'device': 'cuda:x'}, 'auto, cpu, cuda or cuda:N'),
        ({'queue_size': 0}, 'an integer in [1, 100]'),
    ],
)
def test_validate_names_what_is_allowed(changes: dict[str, Any], words: str) -> None:
    reason = params.validate({**params.defaults(), **changes})
    assert reason is not None and words in reason


def test_validate_accepts_good_values() -> None:
    good = {**params.defaults(), 'device': 'cuda:1', 'max_disparity': 512, 'min_disparity': 511}
    assert params.validate(good) is None


def test_descriptors_carry_ranges_and_read_only() -> None:
    from rcl_interfaces.msg import ParameterType

    max_disp = params.descriptor(params.spec('max_disparity'))
    assert max_disp.type == ParameterType.PARAMETER_INTEGER
    assert not max_disp.read_only
    assert (max_disp.integer_range[0].from_value, max_disp.integer_range[0].to_value) == (1, 512)
    assert 'greater than min_disparity' in max_disp.additional_constraints
    model = params.descriptor(params.spec('model'))
    assert model.read_only and "'acvnet'" in model.additional_constraints
    scale = params.descriptor(params.spec('input_scale'))
    assert scale.floating_point_range[0].from_value == 0.1
    # the session's own bound (acv_ros.params does not import torch to read it)
    from acv_core.inference.session import MAX_INPUT_SCALE
    assert scale.floating_point_range[0].to_value == MAX_INPUT_SCALE


@pytest.mark.ros
def test_yaml_file_goes_through_the_node_validation(tmp_path: Path) -> None:
    import rclpy
    from rclpy.exceptions import ParameterException

    from acv_ros.node import StereoNode

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=random_domain_id())
    try:
        node = StereoNode(
            'yaml_check', matcher=RampMatcher(), context=context,
            cli_args=['--ros-args', '--params-file', str(CONFIG)],
        )
        assert {p.name: node.get_parameter(p.name).value for p in params.PARAMETERS} == (
            params.defaults()
        )
        node.stop(5)
        node.destroy_node()

        bad = tmp_path / 'bad.yaml'
        bad.write_text(
            '/**:\n  ros__parameters:\n    min_disparity: 200\n    max_disparity: 100\n'
        )
        with pytest.raises(ParameterException, match='must be less than max_disparity'):
            StereoNode(
                'yaml_bad', matcher=RampMatcher(), context=context,
                cli_args=['--ros-args', '--params-file', str(bad)],
            )
    finally:
        rclpy.try_shutdown(context=context)


def test_launch_file_is_valid_python_with_every_topic_remappable() -> None:
    tree = ast.parse(LAUNCH.read_text(), filename=str(LAUNCH))
    names = {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
    assert 'generate_launch_description' in names
    topics = next(
        ast.literal_eval(node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Assign)
        and any(isinstance(t, ast.Name) and t.id == 'TOPICS' for t in node.targets)
    )
    assert {topic for _, topic, _ in topics} == {
        'left/image_rect', 'right/image_rect', 'left/image_raw', 'right/image_raw',
        'left/camera_info', 'right/camera_info', 'disparity', 'depth', 'confidence', 'points2',
    }
    assert "'stereo_node.yaml'" in LAUNCH.read_text()
    compile(LAUNCH.read_text(), str(LAUNCH), 'exec')


def test_launch_description_builds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip('launch')
    pytest.importorskip('launch_ros')
    # A one-package ament index so that get_package_share_directory finds this checkout.
    index = tmp_path / 'share' / 'ament_index' / 'resource_index' / 'packages'
    index.mkdir(parents=True)
    (index / 'acv_ros').write_text('')
    (tmp_path / 'share' / 'acv_ros').symlink_to(REPO)
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    spec = importlib.util.spec_from_file_location('stereo_node_launch', LAUNCH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    assert description.entities


class _Recorder:
    """Stands in for a launch class: remembers its arguments."""

    made: ClassVar[list[_Recorder]] = []

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args, self.kwargs = args, kwargs
        _Recorder.made.append(self)


def _stub(name: str, **classes: str) -> Any:
    import types

    module = types.ModuleType(name)
    for attribute, kind in classes.items():
        setattr(module, attribute, type(kind, (_Recorder,), {}))
    return module


def test_launch_file_runs_against_recording_stubs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without ROS launch installed: execute the file against stand-ins and check the Node."""
    stubs = {
        'ament_index_python': _stub('ament_index_python'),
        'ament_index_python.packages': _stub('ament_index_python.packages'),
        'launch': _stub('launch'),
        'launch.actions': _stub(
            'launch.actions', DeclareLaunchArgument='DeclareLaunchArgument',
            SetEnvironmentVariable='SetEnvironmentVariable',
        ),
        'launch.conditions': _stub('launch.conditions', IfCondition='IfCondition'),
        'launch.launch_description': _stub(
            'launch.launch_description', LaunchDescription='LaunchDescription'
        ),
        'launch.substitutions': _stub(
            'launch.substitutions', LaunchConfiguration='LaunchConfiguration'
        ),
        'launch_ros': _stub('launch_ros'),
        'launch_ros.actions': _stub('launch_ros.actions', Node='Node'),
    }
    stubs['ament_index_python.packages'].get_package_share_directory = lambda package: (
        str(tmp_path / 'share' / package)
    )
    for name, module in stubs.items():
        monkeypatch.setitem(sys.modules, name, module)
    _Recorder.made.clear()
    spec = importlib.util.spec_from_file_location('stereo_node_launch_stubbed', LAUNCH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.generate_launch_description()

    def made(kind: str) -> list[_Recorder]:
        return [r for r in _Recorder.made if type(r).__name__ == kind]

    arguments = {r.args[0]: r.kwargs['default_value'] for r in made('DeclareLaunchArgument')}
    assert arguments['params_file'] == str(tmp_path / 'share/acv_ros/config/stereo_node.yaml')
    assert arguments['left_image'] == 'left/image_rect'
    assert arguments['use_sim_time'] == 'false'
    (node,) = made('Node')
    assert node.kwargs['package'] == 'acv_ros'
    assert node.kwargs['executable'] == 'stereo_node'
    def shown(target: Any) -> str:  # a launch argument's name, and a literal suffix
        parts = target if isinstance(target, list) else [target]
        return ''.join(p if isinstance(p, str) else f'${p.args[0]}' for p in parts)

    remapped = {source: shown(target) for source, target in node.kwargs['remappings']}
    assert remapped['right/camera_info'] == '$right_camera_info'
    assert remapped['points2'] == '$points'
    # A compressed topic follows its image argument, as image_transport names it.
    assert remapped['left/image_rect/compressed'] == '$left_image/compressed'
    assert remapped['right/image_raw/compressed'] == '$right_image_raw/compressed'
    assert len(remapped) == 14
    assert arguments['left_image_raw'] == 'left/image_raw'
    assert (arguments['image_transport'], arguments['rectify'],
            arguments['publish_points']) == ('raw', 'false', 'false')
    params_file, overrides = node.kwargs['parameters']
    assert params_file.args == ('params_file',)
    for name in ('use_sim_time', 'image_transport', 'rectify', 'publish_points'):
        assert overrides[name].args == (name,)
    (description,) = made('LaunchDescription')
    assert node in description.args[0]
    profiles = {r.args[0]: r.args[1] for r in made('SetEnvironmentVariable')}
    assert profiles['FASTDDS_DEFAULT_PROFILES_FILE'].endswith('config/fastdds_shm.xml')


def test_fastdds_profile_has_a_32_mb_shared_memory_segment() -> None:
    namespace = {'dds': 'http://www.eprosima.com'}
    root = ET.parse(PROFILE).getroot()
    transports = root.findall('.//dds:transport_descriptor', namespace)
    shm = [t for t in transports if t.findtext('dds:type', namespaces=namespace) == 'SHM']
    assert len(shm) == 1
    assert int(shm[0].findtext('dds:segment_size', namespaces=namespace)) == SHM_SEGMENT_BYTES
    participant = root.find('.//dds:participant', namespace)
    assert participant is not None and participant.get('is_default_profile') == 'true'
    used = [e.text for e in participant.findall('.//dds:userTransports/dds:transport_id',
                                                 namespace)]
    assert shm[0].findtext('dds:transport_id', namespaces=namespace) in used


_PROBE = r"""
import glob, os, sys, time
import rclpy
from std_msgs.msg import String
before = set(glob.glob('/dev/shm/fastdds_*'))
rclpy.init()
node = rclpy.create_node('shm_probe_%d' % os.getpid())
pub = node.create_publisher(String, 'shm_probe', 10)
sub = node.create_subscription(String, 'shm_probe', lambda m: None, 10)
time.sleep(0.5)
sizes = [os.path.getsize(p) for p in set(glob.glob('/dev/shm/fastdds_*')) - before]
print('SEGMENTS', max(sizes, default=0))
node.destroy_node()
rclpy.try_shutdown()
"""


@pytest.mark.ros
@pytest.mark.skipif(not Path('/dev/shm').is_dir(), reason='no /dev/shm')
def test_fastdds_profile_loads_and_creates_the_segment() -> None:
    def probe(**extra: str) -> tuple[int, str]:
        env = ros_env(random_domain_id(), **extra)
        env.pop('FASTDDS_DEFAULT_PROFILES_FILE', None)
        env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
        env.update(extra)
        done = subprocess.run(
            [sys.executable, '-c', _PROBE],
            env=env, capture_output=True, text=True, timeout=60, check=False,
        )
        assert done.returncode == 0, done.stderr
        size = int(done.stdout.split('SEGMENTS')[-1])
        return size, done.stdout + done.stderr

    default_size, _ = probe()
    size, output = probe(
        FASTDDS_DEFAULT_PROFILES_FILE=str(PROFILE), FASTRTPS_DEFAULT_PROFILES_FILE=str(PROFILE)
    )
    assert 'XMLPARSER' not in output and 'Error' not in output, output
    assert size >= SHM_SEGMENT_BYTES > default_size
