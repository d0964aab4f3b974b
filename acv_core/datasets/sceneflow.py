"""SceneFlow (FlyingThings3D, Driving, Monkaa) in its published layout.

A family folder holds ``frames_finalpass/`` and / or ``frames_cleanpass/`` and
``disparity/`` with the same tree below them, down to ``left/NNNN.png`` and
``left/NNNN.pfm``:

* FlyingThings3D: ``TRAIN|TEST/<A|B|C>/<NNNN>/left|right/``;
* Driving: ``<focal>/<direction>/<speed>/left|right/``;
* Monkaa: ``<scene>/left|right/``.

The root given may be one family folder or a folder holding several (e.g. ``FlyingThings3D/``,
``Driving/``, ``Monkaa/``). The split is the published one: ``val`` is FlyingThings3D's
``TEST``, ``train`` everything else (its ``TRAIN``, all of Driving and Monkaa). The final
pass (what the official ACVNet trains on) is read where present, else the clean pass.
"""

from __future__ import annotations

from pathlib import Path

from acv_core.datasets.record import PairFiles
from acv_core.errors import InputError

__all__ = [
    'PASSES',
    'is_sceneflow',
    'sceneflow_pairs',
]

#: Image folders, in order of preference.
PASSES = ('frames_finalpass', 'frames_cleanpass')


def _families(root: Path) -> list[Path]:
    def is_family(d: Path) -> bool:
        return (d / 'disparity').is_dir() and any((d / p).is_dir() for p in PASSES)

    if is_family(root):
        return [root]
    return sorted(d for d in root.iterdir() if d.is_dir() and is_family(d))


def is_sceneflow(root: Path) -> bool:
    return bool(_families(root))


def sceneflow_pairs(root: Path, split: str = 'all') -> list[PairFiles]:
    """The left-view pairs of the SceneFlow families under ``root`` in ``split`` (``all``,
    ``train``: all but ``TEST``, ``val``: ``TEST``), sorted by path."""
    pairs = []
    for family in _families(root):
        images = next(family / p for p in PASSES if (family / p).is_dir())
        disparity = family / 'disparity'
        for gt in sorted(disparity.rglob('*.pfm')):
            rel = gt.relative_to(disparity)
            if rel.parent.name != 'left':
                continue
            test = 'TEST' in rel.parts
            if (split == 'val' and not test) or (split == 'train' and test):
                continue
            left = images / rel.with_suffix('.png')
            right = images / rel.parent.parent / 'right' / left.name
            if not left.is_file() or not right.is_file():
                continue  # a frame without images in this pass
            name = f'{family.name}/{rel.parent.parent.as_posix()}/{gt.stem}'
            pairs.append(PairFiles(name=name, left=left, right=right, disparity=gt))
    if not pairs and not _families(root):
        raise InputError(f'{root}: not a SceneFlow folder (expected frames_finalpass/ or '
                         'frames_cleanpass/ and disparity/)')
    return pairs
