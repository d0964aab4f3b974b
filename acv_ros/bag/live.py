"""The live path on this machine: ``acv-bag play`` -> ``stereo_node`` -> ``acv-bag record``.

Three child processes on one DDS domain of their own, discovery kept on this host and the
shared-memory transport profile (``config/fastdds_shm.xml``) loaded in each. Used by
``make demo`` and by the tests that compare the live path with ``acv-bag process``.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from acv_ros.bag.io import BagError, BagReader, TopicNames

__all__ = [
    'ChildProcess',
    'LiveRun',
    'dds_environment',
    'log_tail',
    'node_command',
    'run_live',
    'shm_profile',
]

#: How long the node may take to start (imports, weights) and the tools to discover it.
START_TIMEOUT_S = 120.0
#: The wait for the last outputs lasts at least this many pair intervals.
SETTLE_INTERVALS = 4
#: Bag tools as child processes of the current interpreter.
BAG_COMMAND = (sys.executable, '-m', 'acv_ros.bag.cli')


def shm_profile() -> Path | None:
    """The Fast DDS shared-memory profile: installed share folder, else the source tree."""
    candidates = [Path(sys.prefix) / 'share' / 'acv_ros' / 'config' / 'fastdds_shm.xml',
                  Path(__file__).resolve().parents[2] / 'config' / 'fastdds_shm.xml']
    return next((path for path in candidates if path.is_file()), None)


def dds_environment(domain_id: int | None = None,
                    base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for processes that meet on DDS here only, on a domain of their own."""
    env = dict(os.environ if base is None else base)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(domain_id if domain_id is not None
                               else random.SystemRandom().randint(1, 101))
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    env['PYTHONUNBUFFERED'] = '1'
    profile = shm_profile()
    if profile is not None:
        env['FASTDDS_DEFAULT_PROFILES_FILE'] = str(profile)
    return env


def node_command(parameters: Mapping[str, Any]) -> list[str]:
    """``stereo_node --ros-args -p name:=value ...`` (the console script next to Python)."""
    script = Path(sys.executable).parent / 'stereo_node'
    command = [str(script)] if script.is_file() else [sys.executable, '-m', 'acv_ros.node']
    command.append('--ros-args')
    for name, value in parameters.items():
        if isinstance(value, bool):
            shown = str(value).lower()
        elif isinstance(value, str) and not value:
            shown = "''"
        else:
            shown = str(value)
        command += ['-p', f'{name}:={shown}']
    return command


class ChildProcess:
    """A child process whose output (stdout and stderr) goes to a log file."""

    def __init__(self, args: Sequence[str], env: Mapping[str, str], log: Path) -> None:
        self.args = list(args)
        self.log = Path(log)
        self._out: IO[bytes] = open(self.log, 'wb')  # noqa: SIM115 -- closed in stop()
        self.popen = subprocess.Popen(self.args, env=dict(env), stdout=self._out,
                                      stderr=subprocess.STDOUT)

    def text(self) -> str:
        return self.log.read_text(errors='replace')

    def running(self) -> bool:
        return self.popen.poll() is None

    def wait_for(self, needle: str, timeout_s: float) -> bool:
        """Wait until ``needle`` is in the log; False on timeout or if the process ended."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if needle in self.text():
                return True
            if not self.running():
                break
            time.sleep(0.1)
        return needle in self.text()

    def wait(self, timeout_s: float) -> int | None:
        """Exit status, or None if still running after ``timeout_s``."""
        try:
            return self.popen.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, signum: int = signal.SIGINT, timeout_s: float = 30.0) -> int:
        """Send ``signum`` if still running, wait, kill after ``timeout_s``; exit status."""
        if self.running():
            self.popen.send_signal(signum)
        code = self.wait(timeout_s)
        if code is None:
            self.popen.kill()
            code = self.popen.wait()
        self._out.close()
        return code


@dataclass
class LiveRun:
    """What happened on the live path."""

    recorded: Path
    played_pairs: int
    node_exit: int
    recorder_exit: int
    player_exit: int
    logs: dict[str, str]


def run_live(
    sample: Path,
    recorded: Path,
    *,
    node_parameters: Mapping[str, Any],
    rate: float,
    log_dir: Path,
    record_topics: Sequence[str] = ('/disparity',),
    topics: TopicNames | None = None,
    settle_s: float = 10.0,
    env: Mapping[str, str] | None = None,
    start_timeout_s: float = START_TIMEOUT_S,
    overwrite: bool = False,
    reliable_inputs: bool = True,
) -> LiveRun:
    """Play ``sample`` at ``rate`` into a fresh ``stereo_node`` and record its outputs.

    The recorder starts first and subscribes once the node's publishers exist; the player
    waits for the node's subscriptions. Each recorded topic carries one message per pair,
    so the recorder stops by itself once it has one for every left image of ``sample``;
    the longest wait for that after the last message was played is ``settle_s``, or four
    pair intervals at ``rate`` if longer (it is reached only when the node dropped a pair).
    Every process still running is then stopped with SIGINT (and killed if it hangs).

    ``reliable_inputs`` subscribes the node reliably (``qos_overrides``): a best-effort
    reader drops what arrives before it has matched the player, so the first pair could be
    lost; a reliable one gets it resent.
    """
    topics = topics or TopicNames()
    with BagReader(sample) as bag:
        pairs = bag.message_counts.get(topics.left, 0)
        span_s = (bag.end_time_ns - bag.start_time_ns) / 1e9
    pair_interval_s = span_s / (pairs - 1) / rate if pairs > 1 else 0.0
    settle_s = max(settle_s, SETTLE_INTERVALS * pair_interval_s)
    environment = dict(env) if env is not None else dds_environment()
    log_dir.mkdir(parents=True, exist_ok=True)
    logs = {name: log_dir / f'{name}.log' for name in ('node', 'record', 'play')}
    parameters = dict(node_parameters)
    if reliable_inputs:
        for topic in topics.as_tuple():
            parameters.setdefault(f'qos_overrides.{topic}.subscription.reliability', 'reliable')
    node = ChildProcess(node_command(parameters), environment, logs['node'])
    record_args = [*BAG_COMMAND, 'record', str(recorded), '--topics', *record_topics]
    if pairs:
        record_args += ['--max-messages', str(pairs * len(record_topics))]
    if overwrite:
        record_args.append('--overwrite')
    recorder = ChildProcess(record_args, environment, logs['record'])
    player: ChildProcess | None = None
    codes = {'node': -1, 'record': -1, 'play': -1}
    try:
        if not recorder.wait_for(f'recording {record_topics[0]}', start_timeout_s):
            raise BagError('the node did not come up: ' + log_tail(node.text() or recorder.text()))
        player = ChildProcess(
            [*BAG_COMMAND, 'play', str(sample), '--topics', *topics.as_tuple(),
             '--rate', repr(rate), '--wait-for-subscribers', str(start_timeout_s)],
            environment, logs['play'])
        while player.running():
            if not node.running():
                raise BagError('stereo_node ended during playback: ' + log_tail(node.text()))
            time.sleep(0.2)
        recorder.wait(settle_s)
    finally:
        if player is not None:
            codes['play'] = player.stop()
        codes['record'] = recorder.stop()
        codes['node'] = node.stop()
    return LiveRun(
        recorded=recorded,
        played_pairs=_published(player.text() if player is not None else '', topics.left),
        node_exit=codes['node'],
        recorder_exit=codes['record'],
        player_exit=codes['play'],
        logs={name: path.read_text(errors='replace') for name, path in logs.items()},
    )


def _published(text: str, topic: str) -> int:
    """How many messages the player's summary line reports for ``topic``."""
    marker = f'{topic}: '
    for line in reversed(text.splitlines()):
        if 'published' in line and marker in line:
            count = line.split(marker, 1)[1].split(',')[0].rstrip(')')
            return int(count) if count.isdigit() else 0
    return 0


def log_tail(text: str, lines: int = 5) -> str:
    """The last ``lines`` lines of a log, joined with ' | '."""
    return ' | '.join(text.strip().splitlines()[-lines:]) or '(no output)'
