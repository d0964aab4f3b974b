"""Unsafe files and the network: planted pickles, runtime downloads, what the node opens.

- A planted pickle (unpickling would create a marker file) given as the weights of
  ``stereo_node``, ``acv-stereo infer`` and ``acv-bag process`` is refused with one clear
  line and a non-zero exit, and the marker never appears, also with PyTorch's
  ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD`` set (it only applies where ``weights_only`` is not
  given) and with the pickle disguised as a ``.safetensors`` file. (test_weights.py checks
  the loader itself and test_cli_infer.py the in-process CLI.)
- No runtime downloads: the package code calls ``torch.load`` only with
  ``weights_only=True`` and no download function at all; the matcher, the pipeline and
  ``acv-bag process`` run with every Python connection to another machine refused and empty
  cache folders; the live node runs so too (a ``sitecustomize`` refuses and logs any such
  connection) and holds only DDS's UDP sockets, none connected to another host.
"""

from __future__ import annotations

import ast
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_bag_support import keep_torch_threads  # noqa: F401
from test_node_support import (
    REPO,
    DdsPeer,
    check_disparity_fields,
    make_random_weights,
    random_domain_id,
    ros_env,
    start_node_process,
    textured_pair,
)
from test_reliability_support import (
    is_loopback,
    is_unspecified,
    make_context,
    plant_pickle,
    process_sockets,
)

from acv_ros.bag.cli import main as bag_main
from acv_ros.bag.sample import write_sample

START_TIMEOUT_S = 120.0
PACKAGES = ('acv_core', 'acv_ros')


@pytest.fixture(scope='module')
def weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_random_weights(tmp_path_factory.mktemp('weights') / 'random_fast.safetensors')


def _planted(folder: Path, name: str, kind: str) -> tuple[Path, Path]:
    marker = folder / f'{name}.payload_ran'
    if kind == 'disguised':  # a pickle named like a safetensors file
        path = plant_pickle(folder / 'tmp.pth', marker)
        return path.rename(folder / name), marker
    return plant_pickle(folder / name, marker, kind=kind), marker


def test_the_planted_pickle_is_live(tmp_path: Path) -> None:
    """Control: loaded without weights_only the file does run its payload."""
    import torch

    path, marker = _planted(tmp_path, 'planted.pth', 'torch')
    torch.load(path, weights_only=False)  # deliberate: proves the payload works
    assert marker.exists()


# --- stereo_node ------------------------------------------------------------------------------


@pytest.mark.ros
@pytest.mark.timeout(300)
@pytest.mark.parametrize(('name', 'kind', 'force_no_weights_only'), [
    ('planted.pth', 'torch', False),
    ('planted.ckpt', 'pickle', True),
])
def test_node_refuses_a_planted_pickle(
    tmp_path: Path, name: str, kind: str, force_no_weights_only: bool
) -> None:
    path, marker = _planted(tmp_path, name, kind)
    extra = {'TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD': '1'} if force_no_weights_only else {}
    domain = random_domain_id()
    log = tmp_path / 'node.log'
    process = start_node_process(domain, {'weights': str(path), 'device': 'cpu'},
                                 env=ros_env(domain, **extra), log_path=log)
    code = process.wait(START_TIMEOUT_S)
    output = log.read_text(errors='replace')
    assert code != 0, output
    fatal = [line for line in output.splitlines() if '[FATAL]' in line]
    assert len(fatal) == 1, output
    assert 'cannot start' in fatal[0] and name in fatal[0], fatal[0]
    assert 'refused' in fatal[0] and 'none of its code ran' in fatal[0], fatal[0]
    assert 'Traceback' not in output
    assert not marker.exists(), 'the pickle payload ran'


# --- the command-line tools ---------------------------------------------------------------


@pytest.mark.timeout(300)
def test_acv_stereo_infer_refuses_a_planted_pickle_in_a_real_process(tmp_path: Path) -> None:
    import cv2

    path, marker = _planted(tmp_path, 'planted.tar', 'pickle')
    image = np.random.default_rng(0).integers(0, 256, (32, 64, 3), dtype=np.uint8)
    for side in ('left', 'right'):
        cv2.imwrite(str(tmp_path / f'{side}.png'), image)
    env = dict(os.environ, TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD='1')
    result = subprocess.run(
        [sys.executable, '-m', 'acv_core.cli', 'infer', str(tmp_path / 'left.png'),
         str(tmp_path / 'right.png'), '-o', str(tmp_path / 'd.npy'), '--weights', str(path),
         '--device', 'cpu'],
        capture_output=True, text=True, env=env, cwd=str(REPO), timeout=240, check=False)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert 'refused' in lines[0] and 'none of its code ran' in lines[0]
    assert not marker.exists(), 'the pickle payload ran'
    assert not (tmp_path / 'd.npy').exists()


@pytest.fixture(scope='module')
def sample(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp('sample') / 'sample'
    write_sample(path, pairs=2, size=(64, 48), max_disparity_px=12)
    return path


@pytest.fixture
def forced_no_weights_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """PyTorch's switch back to unrestricted unpickling where weights_only is not given."""
    monkeypatch.setenv('TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD', '1')


@pytest.mark.usefixtures('keep_torch_threads', 'forced_no_weights_only')
@pytest.mark.parametrize(('name', 'kind'), [
    ('planted.pth', 'torch'), ('planted.pt', 'pickle'), ('planted.safetensors', 'disguised'),
])
def test_acv_bag_process_refuses_a_planted_pickle(
    tmp_path: Path, sample: Path, capsys: pytest.CaptureFixture[str], name: str, kind: str,
) -> None:
    path, marker = _planted(tmp_path, name, kind)
    out = tmp_path / 'out'
    code = bag_main(['process', str(sample), str(out), '--weights', str(path), '--device', 'cpu',
                     '--no-progress'])
    err = capsys.readouterr().err
    assert code == 2, err
    (line,) = err.strip().splitlines()
    assert line.startswith('acv-bag process: error: ') and name in line
    assert ('refused' in line and 'none of its code ran' in line) or 'corrupt' in line, line
    assert not marker.exists(), 'the pickle payload ran'
    assert not out.exists()


# --- no runtime downloads ---------------------------------------------------------------


def _package_sources() -> Iterator[tuple[Path, ast.Module]]:
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob('*.py')):
            yield path, ast.parse(path.read_text(), filename=str(path))


#: Calls that fetch from the network or unpickle without restriction.
FORBIDDEN_CALLS = frozenset({
    'load_state_dict_from_url', 'download_url_to_file', 'urlopen', 'urlretrieve',
    'hf_hub_download', 'snapshot_download', 'from_pretrained', 'create_connection',
})
FORBIDDEN_MODULES = frozenset({'requests', 'urllib.request', 'http.client', 'httpx',
                               'huggingface_hub', 'socket', 'dill', 'cloudpickle'})


def test_package_code_has_no_download_and_loads_pickles_weights_only() -> None:
    torch_loads = 0
    for path, tree in _package_sources():
        where = path.relative_to(REPO)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [
                    node.module or '']
                for name in names:
                    assert name not in FORBIDDEN_MODULES, f'{where}:{node.lineno} imports {name}'
            if not isinstance(node, ast.Call):
                continue
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, 'id', '')
            owner = func.value.id if isinstance(func, ast.Attribute) and isinstance(
                func.value, ast.Name) else ''
            assert name not in FORBIDDEN_CALLS, f'{where}:{node.lineno} calls {name}'
            if owner == 'torch' and name == 'hub':
                raise AssertionError(f'{where}:{node.lineno} uses torch.hub')
            if owner == 'pickle' and name in ('load', 'loads', 'Unpickler'):
                raise AssertionError(f'{where}:{node.lineno} unpickles with pickle.{name}')
            if owner == 'torch' and name == 'load':
                torch_loads += 1
                flags = {k.arg: k.value for k in node.keywords}
                value = flags.get('weights_only')
                assert isinstance(value, ast.Constant) and value.value is True, (
                    f'{where}:{node.lineno} calls torch.load without weights_only=True')
    assert torch_loads >= 1  # the checkpoint reader is where it is expected


class NetworkGuard:
    """Refuses (and records) every Python connection, lookup or download off this machine."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.attempts: list[str] = []
        guard = self
        real_connect = socket.socket.connect
        real_getaddrinfo = socket.getaddrinfo

        def host_of(address: Any) -> str:
            return str(address[0]) if isinstance(address, tuple) else str(address)

        def allowed(host: str) -> bool:
            return host in ('localhost', '::1') or host.startswith('127.')

        class GuardedSocket(socket.socket):
            def connect(self, address: Any) -> None:
                if self.family in (socket.AF_INET, socket.AF_INET6) and not allowed(
                        host_of(address)):
                    guard.refuse(f'connect {address}')
                real_connect(self, address)

        def getaddrinfo(host: Any, *args: Any, **kwargs: Any) -> Any:
            if host is not None and not allowed(str(host)):
                guard.refuse(f'getaddrinfo {host}')
            return real_getaddrinfo(host, *args, **kwargs)

        def create_connection(address: Any, *args: Any, **kwargs: Any) -> Any:
            guard.refuse(f'create_connection {address}')

        import urllib.request

        import torch.hub

        def download(*args: Any, **kwargs: Any) -> Any:
            guard.refuse(f'download {args[:1]}')

        monkeypatch.setattr(socket, 'socket', GuardedSocket)
        monkeypatch.setattr(socket, 'getaddrinfo', getaddrinfo)
        monkeypatch.setattr(socket, 'create_connection', create_connection)
        monkeypatch.setattr(urllib.request, 'urlopen', download)
        monkeypatch.setattr(torch.hub, 'load_state_dict_from_url', download)
        monkeypatch.setattr(torch.hub, 'download_url_to_file', download)

    def refuse(self, what: str) -> None:
        self.attempts.append(what)
        raise OSError(f'network access refused by the test: {what}')


CACHE_VARIABLES = ('TORCH_HOME', 'HF_HOME', 'XDG_CACHE_HOME')


@pytest.fixture
def offline(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[NetworkGuard]:
    """Network refused, cache folders empty; afterwards, they must still be empty."""
    folders = []
    for variable in CACHE_VARIABLES:
        folder = tmp_path / variable.lower()
        folder.mkdir()
        monkeypatch.setenv(variable, str(folder))
        folders.append(folder)
    guard = NetworkGuard(monkeypatch)
    yield guard
    for folder in folders:
        assert list(folder.iterdir()) == [], folder


def test_the_network_guard_works(monkeypatch: pytest.MonkeyPatch) -> None:
    guard = NetworkGuard(monkeypatch)
    with pytest.raises(OSError, match='refused'):
        socket.create_connection(('192.0.2.1', 80), timeout=0.1)
    import torch.hub

    with pytest.raises(OSError, match='refused'):
        torch.hub.load_state_dict_from_url('https://download.pytorch.org/models/x.pth')
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
        udp.connect(('127.0.0.1', 9))  # loopback stays allowed
        with pytest.raises(OSError, match='refused'):
            udp.connect(('192.0.2.1', 9))
    assert len(guard.attempts) == 3


@pytest.mark.usefixtures('keep_torch_threads')
def test_matcher_pipeline_and_bag_process_run_offline(
    weights: Path, sample: Path, tmp_path: Path, offline: NetworkGuard,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from test_node_support import plain_image, plain_infos

    from acv_ros.pipeline import build_pipeline
    from acv_ros.sync import StereoFrame

    values = {'weights': str(weights), 'device': 'cpu', 'precision': 'fp32', 'threads': 1,
              'max_disparity': 32}
    pipeline = build_pipeline(values)
    left, right = textured_pair(32, 64, 4)
    left_info, right_info = plain_infos(64, 32)
    frame = StereoFrame(plain_image(left, 'rgb8', 1), plain_image(right, 'rgb8', 1),
                        left_info, right_info, 1, 0)
    result = pipeline.process(frame.left, frame.right, frame.left_info, frame.right_info)
    assert result.disparity.shape == (32, 64) and np.isfinite(result.disparity).all()

    out = tmp_path / 'out'
    assert bag_main(['process', str(sample), str(out), '--weights', str(weights), '--device',
                     'cpu', '--precision', 'fp32', '--threads', '1', '--max-disparity', '16',
                     '--no-progress']) == 0, capsys.readouterr().err
    assert offline.attempts == []


# --- the live node: nothing beyond DDS --------------------------------------------------------


SITECUSTOMIZE = '''
"""Loaded by the node under test: refuses and logs Python network access off this host."""
import os
import socket
import urllib.request

_LOG = os.environ['ACV_TEST_NETWORK_LOG']


def _note(text):
    with open(_LOG, 'a') as log:
        log.write(text + '\\n')


def _allowed(host):
    return host in ('localhost', '::1') or str(host).startswith('127.')


def _refuse(what):
    _note('refused ' + what)
    raise OSError('network access refused by the test: ' + what)


_real_connect = socket.socket.connect
_real_getaddrinfo = socket.getaddrinfo


class _Socket(socket.socket):
    def connect(self, address):
        if self.family in (socket.AF_INET, socket.AF_INET6) and not _allowed(address[0]):
            _refuse('connect %r' % (address,))
        return _real_connect(self, address)


def _getaddrinfo(host, *args, **kwargs):
    if host is not None and not _allowed(host):
        _refuse('getaddrinfo %r' % (host,))
    return _real_getaddrinfo(host, *args, **kwargs)


def _download(*args, **kwargs):
    _refuse('download %r' % (args[:1],))


socket.socket = _Socket
socket.getaddrinfo = _getaddrinfo
socket.create_connection = lambda address, *a, **k: _refuse('create_connection %r' % (address,))
urllib.request.urlopen = _download
_note('guard loaded')
'''


@pytest.mark.ros
@pytest.mark.timeout(300)
def test_node_runs_offline_and_opens_nothing_beyond_dds(weights: Path, tmp_path: Path) -> None:
    guard_dir = tmp_path / 'guard'
    guard_dir.mkdir()
    (guard_dir / 'sitecustomize.py').write_text(textwrap.dedent(SITECUSTOMIZE))
    network_log = tmp_path / 'network.log'
    caches = {name: tmp_path / name.lower() for name in CACHE_VARIABLES}
    for folder in caches.values():
        folder.mkdir()
    domain = random_domain_id()
    python_path = os.pathsep.join(p for p in (str(guard_dir), os.environ.get('PYTHONPATH'))
                                  if p)
    env = ros_env(domain, PYTHONPATH=python_path, ACV_TEST_NETWORK_LOG=str(network_log),
                  **{name: str(folder) for name, folder in caches.items()})
    namespace = f'/acv_offline_{os.getpid()}'
    log = tmp_path / 'node.log'
    process = start_node_process(
        domain, {'weights': str(weights), 'device': 'cpu', 'precision': 'fp32', 'threads': 1,
                 'max_disparity': 32},
        env=env, log_path=log, extra_args=['-r', f'__ns:={namespace}'])
    context = make_context(domain)
    peer = DdsPeer(context, namespace)
    try:
        assert peer.wait(lambda: process.poll() is None and peer.connected(),
                         START_TIMEOUT_S), log.read_text(errors='replace')
        left, right = textured_pair(32, 64, 4)
        _, msg = peer.request_disparity(time.time_ns(), left, right)
        check_disparity_fields(msg, height=32, width=64, max_disparity_px=32)
        sockets = process_sockets(process.pid)
        assert sockets, 'DDS holds sockets'
        protocols = {entry.protocol for entry in sockets}
        assert protocols <= {'UDP', 'UDPv6', 'NETLINK', 'UNIX'}, sockets
        assert {'UDP', 'UDPv6'} & protocols, sockets
        for entry in sockets:  # none connected to another host
            assert not entry.remote or is_unspecified(entry.remote) or is_loopback(
                entry.remote), entry
        assert process.poll() is None
        process.send_signal(signal.SIGTERM)
        assert process.wait(60) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(10)
        peer.close()
        import rclpy

        rclpy.try_shutdown(context=context)
    output = log.read_text(errors='replace')
    assert 'Traceback' not in output
    assert network_log.read_text().splitlines() == ['guard loaded']
    for folder in caches.values():
        assert list(folder.iterdir()) == [], folder
