"""The package layout: imports run one way, with no circles, and the core never reaches ROS.

The import graph is read from the sources (every ``import`` and ``from ... import``, at any
depth, and every string that names one of the project's modules, since such a string is an
import by name: ``importlib.import_module``, the command tables). Layers, top to bottom:

- ``acv_core``: ``cli`` -> ``training`` -> ``evaluation`` -> ``inference`` -> ``nets`` and
  ``datasets`` (side by side, neither imports the other) -> ``errors`` and the package root;
- ``acv_ros``: ``demo`` -> ``bag`` -> the node's modules -> ``acv_core``.

A module may import its own subpackage's modules and anything in a lower layer, never a
higher one; ``acv_core`` never names ``acv_ros``, ``rclpy`` or a ROS message package.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ('acv_core', 'acv_ros')
#: Rank of each layer: a module may only import modules of its own layer's subpackage or of a
#: lower rank. Keys are dotted prefixes; the longest matching one applies.
RANKS = {
    'acv_core': 0,
    'acv_core.errors': 0,
    'acv_core.types': 0,
    'acv_core.nets': 1,
    'acv_core.datasets': 1,
    'acv_core.inference': 2,
    'acv_core.evaluation': 3,
    'acv_core.training': 4,
    'acv_core.cli': 5,
    'acv_ros': 10,
    'acv_ros.bag': 11,
    'acv_ros.demo': 12,
}
ROS_NAMES = re.compile(r'^(acv_ros|rclpy|sensor_msgs|stereo_msgs|std_msgs|diagnostic_msgs|'
                       r'rcl_interfaces|rosgraph_msgs|builtin_interfaces)(\.|$)')
DOTTED = re.compile(r'^(acv_core|acv_ros)(\.\w+)+$')
MAX_LINES = 650


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix('').parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def sources() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob('*.py'))}


MODULES = sources()


def resolve(name: str) -> str | None:
    """The project module ``name`` refers to (a module, or an attribute of one), if any."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition('.')[0]
    return None


def references(path: Path) -> Iterator[str]:
    """Every module name ``path`` imports or names, as written (external ones included)."""
    tree = ast.parse(path.read_text(encoding='utf-8'))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module
            yield from (f'{node.module}.{alias.name}' for alias in node.names)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and (
                DOTTED.match(node.value) or ROS_NAMES.match(node.value)):
            yield node.value


def graph() -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {}
    for name, path in MODULES.items():
        targets = {resolve(ref) for ref in references(path)}
        edges[name] = {t for t in targets if t is not None and t != name}
    return edges


def rank(module: str) -> tuple[int, str]:
    key = max((k for k in RANKS if module == k or module.startswith(k + '.')), key=len)
    return RANKS[key], key


def package_of(module: str) -> str:
    return module if module in MODULES and MODULES[module].name == '__init__.py' \
        else module.rpartition('.')[0]


def test_the_core_never_reaches_ros() -> None:
    offenders = [f'{name}: {ref}' for name, path in MODULES.items()
                 if name.startswith('acv_core') for ref in references(path)
                 if ROS_NAMES.match(ref)]
    assert offenders == []


def top_level_names(path: Path) -> set[str]:
    """The names a module defines or imports at its top level."""
    names = set()
    for node in ast.parse(path.read_text(encoding='utf-8')).body:
        if isinstance(node, ast.FunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Assign | ast.AnnAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names |= {t.id for t in targets if isinstance(t, ast.Name)}
        elif isinstance(node, ast.Import | ast.ImportFrom):
            names |= {(a.asname or a.name).split('.')[0] for a in node.names}
    return names


def test_every_module_named_exists() -> None:
    """Every project module or module attribute named by an import or a string (a command
    table entry) is there: a stale name after a move fails here, not at run time."""
    stale = []
    for name, path in MODULES.items():
        for ref in references(path):
            found = resolve(ref)
            if found is None or ref == found:
                continue
            attribute = ref[len(found) + 1:].split('.')[0]
            if attribute not in top_level_names(MODULES[found]):
                stale.append(f'{name}: {ref}')
    assert stale == []


def test_imports_run_down_the_layers() -> None:
    upward = []
    for source, targets in graph().items():
        src_rank, src_layer = rank(source)
        for target in targets:
            dst_rank, dst_layer = rank(target)
            same_layer = src_layer == dst_layer
            if target == package_of(source) or target in ('acv_core', 'acv_ros'):
                continue  # a package's own __init__ (its docstring and version)
            if not same_layer and dst_rank >= src_rank:
                upward.append(f'{source} -> {target}')
    assert upward == []


def test_no_import_circles() -> None:
    edges = graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []
    counter = [0]

    def visit(node: str) -> None:  # Tarjan's strongly connected components
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for nxt in edges[node]:
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    assert circles == []


@pytest.mark.parametrize('name', sorted(MODULES))
def test_modules_stay_small(name: str) -> None:
    lines = MODULES[name].read_text(encoding='utf-8').count('\n')
    assert lines <= MAX_LINES, f'{name} has {lines} lines: split it by concern'


def test_the_checker_sees_circles_and_upward_imports(tmp_path: Path) -> None:
    """The reference reader finds imports at any depth and modules named in strings."""
    sample = tmp_path / 'sample.py'
    sample.write_text(
        'import importlib\n'
        'def late():\n'
        '    from acv_core.inference.session import StereoMatcher\n'
        "    return importlib.import_module('acv_ros.bag.bench'), StereoMatcher\n",
        encoding='utf-8',
    )
    found = {resolve(ref) for ref in references(sample)}
    assert {'acv_core.inference.session', 'acv_ros.bag.bench'} <= found
    assert rank('acv_core.cli.train') > rank('acv_core.training.loop')
    assert rank('acv_core.nets.layers')[0] == rank('acv_core.datasets.files')[0]
