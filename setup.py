"""ament_python package acv_ros: installs the acv_core and acv_ros Python packages."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'acv_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    description='Dense stereo depth for ROS 2 from ACVNet-Fast and ACVNet (CVPR 2022).',
    license='MIT',
    packages=find_packages(include=['acv_core', 'acv_core.*', 'acv_ros', 'acv_ros.*']),
    package_data={
        'acv_core': ['py.typed', 'pretrained/*.safetensors'],
        'acv_ros': ['py.typed'],
    },
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*')),
        (f'share/{PACKAGE}/launch', glob('launch/*.py')),
    ],
    python_requires='>=3.10',
    install_requires=[
        'torch>=2.3',
        'numpy>=1.24',
        'opencv-python-headless>=4.8',
        'rosbags>=0.10',
        'safetensors>=0.4',
        'tqdm>=4.60',
        'scikit-image>=0.22',
    ],
    extras_require={
        # rclpy and the message packages from PyPI wheels, for machines without a system ROS 2.
        'ros-wheels': [
            'ros-rclpy',
            'ros-sensor-msgs',
            'ros-stereo-msgs',
            'ros-std-msgs',
            'ros-rcl-interfaces',
            'ros-diagnostic-msgs',
            'ros-rosgraph-msgs',
            'ros-rmw-fastrtps-cpp',
        ],
        # ONNX / OpenVINO export and the onnxruntime / openvino backends (docs/performance.md).
        'runtimes': ['onnx==1.23.2', 'onnxruntime==1.31.1', 'openvino==2026.4.1'],
        'test': ['pytest', 'pytest-timeout', 'ruff', 'mypy'],
    },
    zip_safe=False,
    entry_points={
        'console_scripts': [
            'stereo_node = acv_ros.node:main',
            'acv-stereo = acv_core.cli:main',
            'acv-bag = acv_ros.bag.cli:main',
        ],
    },
)
