"""Launch ``stereo_node`` with the parameters of ``config/stereo_node.yaml``.

Every input and output topic is a launch argument, so the node plugs into an existing
camera driver or bag player without a remapping file::

    ros2 launch acv_ros stereo_node.launch.py \
        left_image:=/camera/left/image_rect right_image:=/camera/right/image_rect \
        left_camera_info:=/camera/left/camera_info right_camera_info:=/camera/right/camera_info

``params_file:=my.yaml`` replaces the parameter file, ``namespace:=/stereo`` moves the node,
``use_sim_time:=true`` follows ``/clock`` (``ros2 bag play --clock``, ``acv-bag play
--clock``), and ``shm_profile:=true`` loads ``config/fastdds_shm.xml`` for this node (its peers
need the same profile; see the README).

Cameras (docs/cameras.md): ``image_transport:=compressed`` subscribes the JPEG / PNG
``sensor_msgs/CompressedImage`` topics ``<image topic>/compressed`` (each follows its image
argument: ``left_image:=/cam/left/image_rect`` takes ``/cam/left/image_rect/compressed``),
``rectify:=true`` takes the raw camera images (``left_image_raw``, ``right_image_raw``) and
rectifies them from their camera_info, ``publish_points:=true`` publishes ``points2``. These
three override the values of ``params_file``::

    ros2 launch acv_ros stereo_node.launch.py image_transport:=compressed rectify:=true \
        publish_points:=true left_image_raw:=/camera/left/image_raw \
        right_image_raw:=/camera/right/image_raw
"""

from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
from launch.conditions import IfCondition
from launch.launch_description import LaunchDescription
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = 'acv_ros'

# (launch argument, the node's own topic name, description)
TOPICS = (
    ('left_image', 'left/image_rect', 'left rectified image'),
    ('right_image', 'right/image_rect', 'right rectified image'),
    ('left_image_raw', 'left/image_raw', 'left raw camera image (rectify:=true)'),
    ('right_image_raw', 'right/image_raw', 'right raw camera image (rectify:=true)'),
    ('left_camera_info', 'left/camera_info', 'left camera_info'),
    ('right_camera_info', 'right/camera_info', 'right camera_info'),
    ('disparity', 'disparity', 'stereo_msgs/DisparityImage output'),
    ('depth', 'depth', 'depth output (32FC1, metres)'),
    ('confidence', 'confidence', 'confidence output (32FC1, 0..1)'),
    ('points', 'points2', 'sensor_msgs/PointCloud2 output (publish_points:=true)'),
)
# Image arguments whose CompressedImage topic (image_transport:=compressed) is theirs plus
# /compressed.
IMAGE_ARGUMENTS = ('left_image', 'right_image', 'left_image_raw', 'right_image_raw')
# (launch argument = node parameter, default, description): these override params_file.
PARAMETERS = (
    ('image_transport', 'raw', 'input images: raw or compressed (JPEG / PNG CompressedImage)'),
    ('rectify', 'false', 'true: raw camera images, rectified from their camera_info'),
    ('publish_points', 'false', 'publish the points2 point cloud'),
)


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory(PACKAGE)
    arguments = [
        DeclareLaunchArgument(
            'params_file',
            default_value=os.path.join(share, 'config', 'stereo_node.yaml'),
            description='parameter file of stereo_node',
        ),
        DeclareLaunchArgument('namespace', default_value='', description='node namespace'),
        DeclareLaunchArgument('node_name', default_value='stereo_node', description='node name'),
        DeclareLaunchArgument(
            'use_sim_time', default_value='false', description='follow /clock'
        ),
        DeclareLaunchArgument(
            'shm_profile',
            default_value='false',
            description='load the Fast DDS profile with a 32 MB shared-memory segment',
        ),
    ]
    arguments += [
        DeclareLaunchArgument(name, default_value=topic, description=f'{text} topic')
        for name, topic, text in TOPICS
    ]
    arguments += [
        DeclareLaunchArgument(name, default_value=value, description=f'{text} (overrides '
                              'params_file)')
        for name, value, text in PARAMETERS
    ]
    topics = {name: topic for name, topic, _ in TOPICS}
    remappings = [(topic, LaunchConfiguration(name)) for name, topic, _ in TOPICS]
    remappings += [
        (f'{topics[name]}/compressed', [LaunchConfiguration(name), '/compressed'])
        for name in IMAGE_ARGUMENTS
    ]
    profile = os.path.join(share, 'config', 'fastdds_shm.xml')
    use_profile = IfCondition(LaunchConfiguration('shm_profile'))
    environment = [
        SetEnvironmentVariable('FASTDDS_DEFAULT_PROFILES_FILE', profile, condition=use_profile),
        SetEnvironmentVariable('FASTRTPS_DEFAULT_PROFILES_FILE', profile, condition=use_profile),
    ]
    node = Node(
        package=PACKAGE,
        executable='stereo_node',
        name=LaunchConfiguration('node_name'),
        namespace=LaunchConfiguration('namespace'),
        parameters=[
            LaunchConfiguration('params_file'),
            {
                'use_sim_time': LaunchConfiguration('use_sim_time'),
                **{name: LaunchConfiguration(name) for name, _, _ in PARAMETERS},
            },
        ],
        remappings=remappings,
        output='screen',
        emulate_tty=True,
    )
    return LaunchDescription([*arguments, *environment, node])
