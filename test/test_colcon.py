"""colcon builds the package, and stereo_node starts the way `ros2 run acv_ros stereo_node` does.

No system ROS here: colcon comes from PyPI and rclpy from the ROS 2 wheels in the venv. The
build goes to a temporary workspace (the checkout is not written to); the node is then
resolved through the ament index exactly like ``ros2 run`` (package prefix ->
``lib/acv_ros/stereo_node``), started with the environment ``install/setup.bash`` would
give, checked to answer on DDS, and stopped with SIGINT.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_node_support import REPO, make_random_weights, random_domain_id, ros_env

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(600)]

COLCON = Path(sys.executable).parent / 'colcon'


def ros2_run_executable(package: str, executable: str, env: dict[str, str]) -> Path:
    """Resolve ``ros2 run <package> <executable>`` as ros2run does, with ``env``'s index."""
    code = (
        'import sys\n'
        'from ament_index_python.packages import get_package_prefix\n'
        f'print(get_package_prefix({package!r}))\n'
    )
    done = subprocess.run(
        [sys.executable, '-c', code], env=env, capture_output=True, text=True, check=True,
        cwd=Path(env['AMENT_PREFIX_PATH'].split(os.pathsep)[0]),
    )
    path = Path(done.stdout.strip()) / 'lib' / package / executable
    assert path.is_file() and os.access(path, os.X_OK), path
    return path


@pytest.fixture(scope='module')
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not COLCON.exists():
        pytest.skip('colcon is not installed in this environment')
    root = tmp_path_factory.mktemp('colcon_ws')
    before = set(os.listdir(REPO))
    done = subprocess.run(
        [
            str(COLCON), '--log-base', str(root / 'log'), 'build',
            '--base-paths', str(REPO),
            '--packages-select', 'acv_ros',
            '--build-base', str(root / 'build'),
            '--install-base', str(root / 'install'),
            '--event-handlers', 'console_direct-',
        ],
        cwd=root, capture_output=True, text=True, timeout=500, check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    (root / 'new_in_checkout.txt').write_text('\n'.join(sorted(set(os.listdir(REPO)) - before)))
    return root


def installed_env(workspace: Path, domain_id: int) -> dict[str, str]:
    """What ``source install/setup.bash`` adds for this package."""
    prefix = workspace / 'install' / 'acv_ros'
    env = ros_env(domain_id)
    site = prefix / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}'
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        p for p in (str(prefix), env.get('AMENT_PREFIX_PATH', '')) if p
    )
    env['PYTHONPATH'] = os.pathsep.join(
        p for p in (str(site / 'site-packages'), env.get('PYTHONPATH', '')) if p
    )
    return env


def test_install_tree(workspace: Path) -> None:
    share = workspace / 'install' / 'acv_ros' / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'acv_ros').is_file()
    assert (share / 'acv_ros' / 'package.xml').is_file()
    assert (share / 'acv_ros' / 'config' / 'stereo_node.yaml').is_file()
    assert (share / 'acv_ros' / 'config' / 'fastdds_shm.xml').is_file()
    assert (share / 'acv_ros' / 'launch' / 'stereo_node.launch.py').is_file()
    for script in ('stereo_node', 'acv-bag', 'acv-stereo'):
        assert (workspace / 'install' / 'acv_ros' / 'lib' / 'acv_ros' / script).is_file()
    # The build wrote nothing into the checkout.
    assert (workspace / 'new_in_checkout.txt').read_text() == ''


def test_ros2_run_resolves_and_starts_the_installed_node(
    workspace: Path, tmp_path: Path
) -> None:
    import rclpy

    domain_id = random_domain_id()
    env = installed_env(workspace, domain_id)
    executable = ros2_run_executable('acv_ros', 'stereo_node', env)
    # The installed copy is what runs, not the checkout.
    done = subprocess.run(
        [sys.executable, '-c', 'import acv_ros.node, acv_core; print(acv_ros.node.__file__)'],
        env=env, capture_output=True, text=True, check=True, cwd=tmp_path,
    )
    assert done.stdout.strip().startswith(str(workspace / 'install'))

    weights = make_random_weights(tmp_path / 'random.safetensors')
    log = tmp_path / 'node.log'
    with log.open('wb') as out:
        process = subprocess.Popen(
            [str(executable), '--ros-args', '-r', '__node:=colcon_stereo',
             '-p', f'weights:={weights}', '-p', 'device:=cpu', '-p', 'threads:=1'],
            env=env, stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path,
        )
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        node = rclpy.create_node('colcon_probe', context=context)
        from rcl_interfaces.srv import GetParameters

        client = node.create_client(GetParameters, '/colcon_stereo/get_parameters')
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not client.service_is_ready():
            assert process.poll() is None, log.read_text(errors='replace')
            time.sleep(0.1)
        assert client.service_is_ready(), log.read_text(errors='replace')
        future = client.call_async(GetParameters.Request(names=['max_disparity', 'model']))
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        executor.spin_until_future_complete(future, timeout_sec=30)
        values = future.result().values
        assert (values[0].integer_value, values[1].string_value) == (192, 'acvnet_fast')
        topics = dict(node.get_topic_names_and_types())
        assert topics.get('/disparity') == ['stereo_msgs/msg/DisparityImage']
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        process.send_signal(signal.SIGINT)
        code = process.wait(60)
    output = log.read_text(errors='replace')
    assert code == 0, output
    assert 'Traceback' not in output


def test_pip_console_script_is_the_same_node(tmp_path: Path) -> None:
    script = shutil.which('stereo_node', path=str(Path(sys.executable).parent))
    assert script is not None, 'pip install did not create the stereo_node console script'
    done = subprocess.run(
        [script, '--ros-args', '-p', f'weights:={tmp_path / "missing.safetensors"}'],
        env=ros_env(random_domain_id()), capture_output=True, text=True, timeout=120,
        check=False,
    )
    assert done.returncode == 2
    assert 'cannot start' in done.stdout + done.stderr
