"""Reading and writing network weights, safely and strictly.

The project's own format is `safetensors <https://github.com/huggingface/safetensors>`_: a
plain table of tensors that cannot carry code, with a string header in which we store a
:class:`WeightsMetadata` (variant, max disparity trained at, training data, version and free
form extras), so a file cannot be run as the wrong network.

PyTorch checkpoints (``.ckpt``, ``.pth``, ``.tar``, ``.pt``), such as the official ACVNet
release, are read with ``torch.load(map_location='cpu', weights_only=True)`` only: the
restricted unpickler accepts tensors and plain containers and refuses anything that names a
callable, *before* calling it, so a planted pickle cannot run code. The state dict is taken
from a top-level ``'model'`` or ``'state_dict'`` entry when there is one, and the
``module.`` (DataParallel) and ``_orig_mod.`` (``torch.compile``) prefixes are stripped.

Loading into a network is strict: missing keys, unexpected keys and wrong shapes are all
reported together, naming the file and the first offending keys, and the network is left
untouched. Nothing is ever filtered silently.
"""

from __future__ import annotations

import os
import pickle
import re
import tempfile
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import Tensor, nn

from acv_core.errors import InputError, WeightsError

__all__ = [
    'AGGREGATION_REMOVED_KEY',
    'BLEND_13_VERSION_SUFFIX',
    'BLEND_VERSION_SUFFIX',
    'CHECKPOINT_SUFFIXES',
    'DISPARITY_RANGES_KEY',
    'FULL_REFINEMENT_PREFIX',
    'FUSION_VERSION_SUFFIX',
    'HALF_AGGREGATION_PREFIXES',
    'NO_AGGREGATION_VERSION_MARK',
    'REFINEMENT_VERSION_MARK',
    'SAFETENSORS_SUFFIX',
    'WeightsMetadata',
    'build_for_weights',
    'check_full_refinement_layout',
    'check_state_dict',
    'default_weights_path',
    'fit_full_refinement',
    'full_refinement_state',
    'half_aggregation_for',
    'has_full_refinement',
    'has_half_aggregation',
    'load_model',
    'load_state_dict_strict',
    'load_weights',
    'refinement_steps_of',
    'save_weights',
    'strip_half_aggregation',
    'with_fusion_suffix',
    'with_refinement_steps',
    'without_aggregation_version',
    'without_full_refinement',
    'without_fusion_suffix',
    'without_half_aggregation',
]

SAFETENSORS_SUFFIX = '.safetensors'
#: File name endings read as PyTorch checkpoints (always with ``weights_only=True``).
CHECKPOINT_SUFFIXES = ('.ckpt', '.pth', '.tar', '.pt')
#: Prefixes added by ``nn.DataParallel`` / DistributedDataParallel and ``torch.compile``.
WRAPPER_PREFIXES = ('module.', '_orig_mod.')
#: Top-level checkpoint entries that hold the state dict (official trainer: ``'model'``).
STATE_DICT_ENTRIES = ('model', 'state_dict')
#: How many offending keys an error message names.
KEYS_SHOWN = 5
#: Folder of the weights shipped inside the package.
PRETRAINED_DIR = Path(__file__).resolve().parents[1] / 'pretrained'
#: Key prefix of ACVNet-Fast's optional full-resolution refinement (acv_core.nets.refinement).
FULL_REFINEMENT_PREFIX = 'refine_full.'
#: Key prefixes of ACVNet-Fast's half-resolution sparse volume and aggregation, which weights
#: may leave out (:func:`without_half_aggregation`).
HALF_AGGREGATION_PREFIXES = ('concatconv.', 'dres0.', 'dres1.', 'classif.')
#: Added to the network's version in weights without its half-resolution aggregation.
NO_AGGREGATION_VERSION_MARK = '-noagg'
#: Metadata key: the version whose network the half-resolution aggregation was taken out of
#: (its validation figures in the metadata were measured with it).
AGGREGATION_REMOVED_KEY = 'half_aggregation_removed_from'
#: Default max disparity when neither the caller nor the weights say otherwise.
DEFAULT_MAX_DISPARITY_PX = 192

_META_PREFIX = 'acv.'
_EXTRA_PREFIX = 'acv.extra.'
_META_FIELDS = ('variant', 'max_disparity_px', 'training_data', 'version')
#: Metadata extra: the maximum disparities the weights were trained to run at.
DISPARITY_RANGES_KEY = 'disparity_ranges'


#: What ``acv-stereo train-refinement`` appends to a version, with the refinement's steps in
#: all (a continued run adds to them): ``<network>+fullres<N>``.
REFINEMENT_VERSION_MARK = '+fullres'
#: What ``acv-stereo train-fusion`` appends: a fusion with the far choice alone ...
FUSION_VERSION_SUFFIX = '+sgbm-fusion'
#: ... and one with the near blend (:attr:`acv_core.inference.fusion.SgbmFusion.near`) over
#: all 16 measures of :data:`acv_core.inference.fusion.FEATURE_NAMES`.
BLEND_VERSION_SUFFIX = '+sgbm-blend16'
#: A near blend fitted before the roughness and density measures (over the first 13).
BLEND_13_VERSION_SUFFIX = '+sgbm-blend'
_FUSION_SUFFIXES = (BLEND_VERSION_SUFFIX, BLEND_13_VERSION_SUFFIX, FUSION_VERSION_SUFFIX)


def without_fusion_suffix(version: str) -> str:
    """``version`` without the suffix a fitted fusion added to it."""
    for suffix in _FUSION_SUFFIXES:
        if version.endswith(suffix):
            return version.removesuffix(suffix)
    return version


def with_fusion_suffix(version: str, *, near_blend: bool) -> str:
    """``version`` with the suffix of a newly fitted fusion in place of any earlier one."""
    suffix = BLEND_VERSION_SUFFIX if near_blend else FUSION_VERSION_SUFFIX
    return without_fusion_suffix(version) + suffix


def refinement_steps_of(version: str) -> tuple[str, int | None]:
    """``version`` without its fusion suffix, split at its :data:`REFINEMENT_VERSION_MARK`:
    the version before it and the refinement's steps in all, None where it has none."""
    base, marked, after = without_fusion_suffix(version).partition(REFINEMENT_VERSION_MARK)
    return base, (int(after) if marked and after.isdigit() else None)


def without_aggregation_version(version: str) -> str:
    """``version`` of weights whose network lost its half-resolution aggregation
    (:func:`without_half_aggregation`): :data:`NO_AGGREGATION_VERSION_MARK` after the
    network's own version, once; a refinement's steps and any fusion suffix are dropped
    (whoever writes the new weights adds their own)."""
    base, steps = refinement_steps_of(version)
    if not base.endswith(NO_AGGREGATION_VERSION_MARK):
        base += NO_AGGREGATION_VERSION_MARK
    return base if steps is None else with_refinement_steps(base, steps)


def with_refinement_steps(base: str, steps: int) -> str:
    """The version of a refinement trained ``steps`` steps in all on the network ``base``."""
    return f'{base}{REFINEMENT_VERSION_MARK}{steps}'


@dataclass(frozen=True)
class WeightsMetadata:
    """What produced a set of weights; stored in the safetensors header.

    Attributes:
        variant: network the weights belong to (``'acvnet_fast'`` or ``'acvnet'``).
        max_disparity_px: max disparity the network was trained at, in pixels.
        training_data: short description of the training data (e.g. ``'synthetic v1'``).
        version: version of these weights.
        extra: free-form strings (recipe, iterations, validation figures ...).
    """

    variant: str
    max_disparity_px: int
    training_data: str
    version: str
    extra: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.variant, str) or not self.variant:
            raise InputError(f'metadata variant must be a non-empty string: got {self.variant!r}')
        if (
            not isinstance(self.max_disparity_px, int)
            or isinstance(self.max_disparity_px, bool)
            or self.max_disparity_px <= 0
        ):
            raise InputError(
                f'metadata max_disparity_px must be a positive int: got {self.max_disparity_px!r}'
            )
        for name in ('training_data', 'version'):
            if not isinstance(getattr(self, name), str):
                raise InputError(f'metadata {name} must be a string: got {getattr(self, name)!r}')
        for key, value in self.extra.items():
            if not isinstance(key, str) or not isinstance(value, str) or not key:
                raise InputError(
                    f'metadata extra must map non-empty strings to strings: got {key!r}: {value!r}'
                )

    @property
    def disparity_ranges(self) -> tuple[int, ...]:
        """The maximum disparities (px) the weights were trained to run at, increasing: the
        ``disparity_ranges`` extra (comma-separated, written by ``acv-stereo train``), else
        just ``max_disparity_px`` (also when that extra is unreadable)."""
        listed = self.extra.get(DISPARITY_RANGES_KEY, '')
        try:
            ranges = sorted({int(part) for part in listed.split(',')}) if listed else []
        except ValueError:
            ranges = []
        if not ranges or ranges[0] < 1:
            return (self.max_disparity_px,)
        return tuple(ranges)

    def to_header(self) -> dict[str, str]:
        """The string table written into the safetensors header."""
        header = {'format': 'pt'}
        header.update({_META_PREFIX + name: str(getattr(self, name)) for name in _META_FIELDS})
        header.update({_EXTRA_PREFIX + key: value for key, value in self.extra.items()})
        return header

    @classmethod
    def from_header(
        cls, header: Mapping[str, str] | None, *, source: str
    ) -> WeightsMetadata | None:
        """Parse :meth:`to_header` output; ``None`` when the file carries no such metadata."""
        if not header or _META_PREFIX + 'variant' not in header:
            return None
        missing = [name for name in _META_FIELDS if _META_PREFIX + name not in header]
        if missing:
            raise WeightsError(f'{source}: weights metadata lacks {", ".join(missing)}')
        raw_max = header[_META_PREFIX + 'max_disparity_px']
        try:
            max_disparity_px = int(raw_max)
        except ValueError:
            raise WeightsError(
                f'{source}: weights metadata max_disparity_px is not an integer: {raw_max!r}'
            ) from None
        extra = {
            key[len(_EXTRA_PREFIX) :]: value
            for key, value in header.items()
            if key.startswith(_EXTRA_PREFIX)
        }
        try:
            return cls(
                variant=header[_META_PREFIX + 'variant'],
                max_disparity_px=max_disparity_px,
                training_data=header[_META_PREFIX + 'training_data'],
                version=header[_META_PREFIX + 'version'],
                extra=extra,
            )
        except InputError as exc:
            raise WeightsError(f'{source}: bad weights metadata: {exc}') from None


def _first(keys: Iterable[str]) -> str:
    listed = list(keys)
    shown = ', '.join(listed[:KEYS_SHOWN])
    more = f' and {len(listed) - KEYS_SHOWN} more' if len(listed) > KEYS_SHOWN else ''
    return f'{shown}{more}'


def _one_line(exc: BaseException) -> str:
    """``Type: first line of the message`` for one-line error reports."""
    lines = str(exc).strip().splitlines()
    return f'{type(exc).__name__}: {lines[0]}' if lines else type(exc).__name__


def _check_path(path: str | os.PathLike[str]) -> Path:
    file = Path(path)
    if not file.exists():
        raise WeightsError(f'weights file {file} not found')
    if not file.is_file():
        raise WeightsError(f'weights file {file} is not a regular file')
    return file


def _strip_prefixes(state: Mapping[str, Any], *, source: str) -> dict[str, Tensor]:
    """Remove wrapper prefixes and make sure every entry is a tensor."""
    stripped: dict[str, Tensor] = {}
    for raw_key, value in state.items():
        if not isinstance(raw_key, str):
            raise WeightsError(f'{source}: state dict key {raw_key!r} is not a string')
        key = raw_key
        while key.startswith(WRAPPER_PREFIXES):
            key = key.split('.', 1)[1]
        if not isinstance(value, Tensor):
            raise WeightsError(
                f'{source}: entry {raw_key!r} is a {type(value).__name__}, not a tensor'
            )
        if key in stripped:
            raise WeightsError(f'{source}: key {key!r} appears twice once prefixes are removed')
        stripped[key] = value
    return stripped


def _unpickler_reason(message: str) -> str:
    """The one informative line of a ``weights_only`` refusal."""
    match = re.search(r'\bGLOBAL ([\w.]+)', message)
    if match:
        return f'it references {match.group(1)}, which could run code'
    text = re.sub(r'\x1b\[[0-9;]*m', '', message)
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    for index, line in enumerate(lines):
        marker = 'WeightsUnpickler error:'
        if marker in line:
            reason = line.split(marker, 1)[1].strip()
            if not reason and index + 1 < len(lines):
                reason = lines[index + 1]
            return reason.rstrip('.') or 'unsupported content'
    return 'unsupported content'


def _load_checkpoint(file: Path) -> dict[str, Tensor]:
    source = str(file)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')  # protocol notices would break one-line errors
            obj = torch.load(file, map_location='cpu', weights_only=True)
    except pickle.UnpicklingError as exc:
        raise WeightsError(
            f'{source}: refused: not a tensor-only checkpoint ({_unpickler_reason(str(exc))}); '
            'it was read with weights_only=True and none of its code ran'
        ) from None
    except Exception as exc:  # the restricted unpickler fails in many ways on garbage
        raise WeightsError(
            f'{source}: unreadable or corrupt checkpoint ({_one_line(exc)})'
        ) from None
    if not isinstance(obj, Mapping):
        raise WeightsError(f'{source}: holds a {type(obj).__name__}, not a state dict')
    for entry in STATE_DICT_ENTRIES:
        if entry in obj:
            state = obj[entry]
            if not isinstance(state, Mapping):
                raise WeightsError(
                    f'{source}: entry {entry!r} is a {type(state).__name__}, not a state dict'
                )
            return _strip_prefixes(state, source=source)
    return _strip_prefixes(obj, source=source)


def _load_safetensors(file: Path) -> tuple[dict[str, Tensor], WeightsMetadata | None]:
    source = str(file)
    try:
        with safe_open(str(file), framework='pt', device='cpu') as reader:
            header = reader.metadata()
            # safe_open readers are not iterable: .keys() is needed.
            state = {key: reader.get_tensor(key) for key in reader.keys()}  # noqa: SIM118
    except (SafetensorError, OSError, ValueError, RuntimeError, TypeError) as exc:
        raise WeightsError(
            f'{source}: unreadable or corrupt safetensors file ({_one_line(exc)})'
        ) from None
    metadata = WeightsMetadata.from_header(header, source=source)
    return _strip_prefixes(state, source=source), metadata


def load_weights(
    path: str | os.PathLike[str], *, variant: str
) -> tuple[dict[str, Tensor], WeightsMetadata | None]:
    """Read a state dict (on the CPU) and its metadata, refusing weights of another variant.

    ``.safetensors`` files carry :class:`WeightsMetadata` (``None`` for files written by other
    tools); PyTorch checkpoints carry none. Any problem raises :class:`WeightsError` naming
    the file.
    """
    file = _check_path(path)
    suffix = file.suffix.lower()
    if suffix == SAFETENSORS_SUFFIX:
        state, metadata = _load_safetensors(file)
    elif suffix in CHECKPOINT_SUFFIXES:
        state, metadata = _load_checkpoint(file), None
    else:
        known = ', '.join((SAFETENSORS_SUFFIX, *CHECKPOINT_SUFFIXES))
        raise WeightsError(f'{file}: unknown weights format {suffix!r}; expected one of {known}')
    if metadata is not None and metadata.variant != variant:
        raise WeightsError(
            f'{file}: holds {metadata.variant} weights, which cannot run as {variant}'
        )
    if not state:
        raise WeightsError(f'{file}: holds no tensors')
    return state, metadata


def check_state_dict(model: nn.Module, state: Mapping[str, Tensor], *, source: str) -> None:
    """Raise :class:`WeightsError` unless ``state`` fits ``model`` exactly.

    Every key present, none extra, every shape equal, floating-point where the network is
    (and integer where it is not), and no NaN or infinity in any floating-point tensor.
    """
    expected = model.state_dict()
    missing = [key for key in expected if key not in state]
    unexpected = [key for key in state if key not in expected]
    wrong_shape = [
        f'{key} (file {list(state[key].shape)}, network {list(value.shape)})'
        for key, value in expected.items()
        if key in state and state[key].shape != value.shape
    ]
    # A float parameter stored as integers (or the reverse) would be cast silently.
    wrong_kind = [
        f'{key} (file {state[key].dtype}, network {value.dtype})'
        for key, value in expected.items()
        if key in state and state[key].is_floating_point() != value.is_floating_point()
    ]
    not_finite = [
        key
        for key, value in state.items()
        if key in expected and value.is_floating_point() and not bool(value.isfinite().all())
    ]
    problems = []
    if missing:
        problems.append(f'{len(missing)} missing keys: {_first(missing)}')
    if unexpected:
        problems.append(f'{len(unexpected)} unexpected keys: {_first(unexpected)}')
    if wrong_shape:
        problems.append(f'{len(wrong_shape)} wrong shapes: {_first(wrong_shape)}')
    if wrong_kind:
        problems.append(f'{len(wrong_kind)} wrong dtypes: {_first(wrong_kind)}')
    if not_finite:
        problems.append(f'{len(not_finite)} tensors with NaN or infinity: {_first(not_finite)}')
    if problems:
        name = getattr(model, 'variant', type(model).__name__)
        raise WeightsError(f'{source}: weights do not fit {name}: ' + '; '.join(problems))


def load_state_dict_strict(model: nn.Module, state: Mapping[str, Tensor], *, source: str) -> None:
    """Check ``state`` against ``model`` (see :func:`check_state_dict`), then load it.

    The model is modified only when every key and shape fits: never a partial load.
    """
    check_state_dict(model, state, source=source)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:  # e.g. a dtype that cannot be copied
        raise WeightsError(f'{source}: weights do not load ({_one_line(exc)})') from None


def _state_dict_of(model_or_state_dict: nn.Module | Mapping[str, Tensor]) -> dict[str, Tensor]:
    if isinstance(model_or_state_dict, nn.Module):
        state: Mapping[str, Any] = model_or_state_dict.state_dict()
    else:
        state = model_or_state_dict
    tensors = _strip_prefixes(state, source='state dict to save')
    # safetensors refuses shared or strided storage: give every tensor its own memory.
    return {key: value.detach().to('cpu').contiguous().clone() for key, value in tensors.items()}


def save_weights(
    path: str | os.PathLike[str],
    model_or_state_dict: nn.Module | Mapping[str, Tensor],
    metadata: WeightsMetadata,
) -> None:
    """Write weights and metadata as ``.safetensors`` (atomically: a temp file, then rename),
    readable by everyone (mode 0644, as the export cache's files; the temp file's own is 0600)."""
    file = Path(path)
    if file.suffix.lower() != SAFETENSORS_SUFFIX:
        raise WeightsError(f'{file}: weights are saved as {SAFETENSORS_SUFFIX} files only')
    if not isinstance(metadata, WeightsMetadata):
        raise InputError(f'metadata must be a WeightsMetadata: got {type(metadata).__name__}')
    model_variant = getattr(model_or_state_dict, 'variant', None)
    if model_variant is not None and model_variant != metadata.variant:
        raise WeightsError(
            f'{file}: metadata says {metadata.variant} but the network is {model_variant}'
        )
    tensors = _state_dict_of(model_or_state_dict)
    if not tensors:
        raise WeightsError(f'{file}: nothing to save (empty state dict)')
    file.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=file.name + '.', suffix='.tmp', dir=file.parent)
    os.close(fd)
    try:
        save_file(tensors, tmp_name, metadata=metadata.to_header())
        os.chmod(tmp_name, 0o644)
        os.replace(tmp_name, file)
    finally:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)


def has_full_refinement(state: Mapping[str, Tensor]) -> bool:
    """Whether a state dict holds the optional full-resolution refinement
    (:mod:`acv_core.nets.refinement`, keys under :data:`FULL_REFINEMENT_PREFIX`)."""
    return any(key.startswith(FULL_REFINEMENT_PREFIX) for key in state)


def check_full_refinement_layout(state: Mapping[str, Tensor], *, source: str) -> None:
    """Raise :class:`WeightsError` when ``state`` holds a full-resolution refinement of a
    layout this version does not run (other candidate disparities or inputs)."""
    from acv_core.nets.refinement import RUNNABLE_WORDS, describe_layout, is_runnable_layout

    given = full_refinement_state(state)
    if given and not is_runnable_layout(given):
        raise WeightsError(
            f'{source}: its full-resolution refinement is of another layout '
            f'({describe_layout(given)}; this version runs {RUNNABLE_WORDS}); continue an '
            'earlier one into this one with acv-stereo train-refinement --weights FILE '
            '--init-refinement, or leave it out (load_model(..., full_refinement=False))')


def fit_full_refinement(model: nn.Module, state: Mapping[str, Tensor]) -> None:
    """Give ``model`` (built with ``full_refinement=True``) a full-resolution refinement of
    the layout ``state`` holds (checked by :func:`check_full_refinement_layout`), so that
    ``state`` loads into it."""
    from acv_core.nets.refinement import refinement_for

    given = full_refinement_state(state)
    if given and getattr(model, 'refine_full', None) is not None:
        model.refine_full = refinement_for(given)


def build_for_weights(variant: str, state: Mapping[str, Tensor], *, max_disparity_px: int,
                      source: str) -> nn.Module:
    """``variant`` built to take ``state``: with a full-resolution refinement of the layout
    ``state`` holds, when it holds one (:func:`check_full_refinement_layout` first)."""
    from acv_core.nets.builder import build_model

    check_full_refinement_layout(state, source=source)
    model = build_model(variant, max_disparity_px=max_disparity_px,
                        full_refinement=has_full_refinement(state),
                        half_aggregation=half_aggregation_for(variant, state))
    fit_full_refinement(model, state)
    return model


def full_refinement_state(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The full-resolution refinement's entries of ``state``, keys without the prefix (empty
    when it has none): what :class:`~acv_core.nets.refinement.FullResolutionRefinement` loads."""
    return {k[len(FULL_REFINEMENT_PREFIX):]: v for k, v in state.items()
            if k.startswith(FULL_REFINEMENT_PREFIX)}


def without_full_refinement(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """``state`` less the full-resolution refinement's entries."""
    return {k: v for k, v in state.items() if not k.startswith(FULL_REFINEMENT_PREFIX)}


def has_half_aggregation(state: Mapping[str, Tensor]) -> bool:
    """Whether an ACVNet-Fast state dict holds the half-resolution sparse volume and
    aggregation (keys under :data:`HALF_AGGREGATION_PREFIXES`)."""
    return any(key.startswith(HALF_AGGREGATION_PREFIXES) for key in state)


def half_aggregation_for(variant: str, state: Mapping[str, Tensor]) -> bool:
    """Whether ``variant`` built for ``state`` has the half-resolution aggregation: ACVNet
    always, ACVNet-Fast where the state holds it (an empty state: the default network, with
    it)."""
    return variant != 'acvnet_fast' or not state or has_half_aggregation(state)


def without_half_aggregation(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """An ACVNet-Fast ``state`` less its half-resolution sparse volume and aggregation: the
    network it loads into outputs the attention's peak estimate, and a full-resolution
    refinement the state holds corrects that instead."""
    return {k: v for k, v in state.items() if not k.startswith(HALF_AGGREGATION_PREFIXES)}


def strip_half_aggregation(state: Mapping[str, Tensor], meta: WeightsMetadata
                           ) -> tuple[dict[str, Tensor], WeightsMetadata]:
    """Weights (``state`` and ``meta``) without ACVNet-Fast's half-resolution aggregation:
    its keys dropped, the version marked (:func:`without_aggregation_version`) and the version
    it was taken out of recorded under :data:`AGGREGATION_REMOVED_KEY`; weights already
    without it come back as they are."""
    if not has_half_aggregation(state):
        return dict(state), meta
    extra = {**meta.extra, AGGREGATION_REMOVED_KEY: meta.version}
    return without_half_aggregation(state), replace(
        meta, version=without_aggregation_version(meta.version), extra=extra)


def default_weights_path(variant: str) -> Path | None:
    """The shipped weights of ``variant`` (``acv_core/pretrained/<variant>.safetensors``), if
    any."""
    candidate = PRETRAINED_DIR / f'{variant}{SAFETENSORS_SUFFIX}'
    return candidate if candidate.is_file() else None


def load_model(
    variant: str,
    weights: str | os.PathLike[str] | None,
    *,
    max_disparity_px: int | None = None,
    full_refinement: bool = True,
    half_aggregation: bool = True,
) -> tuple[nn.Module, WeightsMetadata | None]:
    """Build ``variant``, load ``weights`` strictly and return it in eval mode.

    A full-resolution refinement the weights hold is built and loaded too, or, with
    ``full_refinement=False``, left out (the network alone, as a new one is trained for).
    ``half_aggregation=False`` leaves out ACVNet-Fast's half-resolution aggregation
    (:func:`without_half_aggregation`) where the weights hold it.

    ``weights=None`` uses the shipped default weights of the variant, or raises
    :class:`WeightsError` when none are shipped. ``max_disparity_px=None`` takes the value
    the weights were trained at (from their metadata), else 192.
    """
    if weights is None:
        shipped = default_weights_path(variant)
        if shipped is None:
            raise WeightsError(
                f'no default weights are shipped for {variant}; give a weights file '
                f'(--weights PATH, or the weights argument): {SAFETENSORS_SUFFIX} or an '
                'official .ckpt/.pth checkpoint'
            )
        weights = shipped
    state, metadata = load_weights(weights, variant=variant)
    if max_disparity_px is None:
        max_disparity_px = (
            metadata.max_disparity_px if metadata is not None else DEFAULT_MAX_DISPARITY_PX
        )
    if not full_refinement:
        state = without_full_refinement(state)
    if not half_aggregation:
        state = without_half_aggregation(state)
    model = build_for_weights(variant, state, max_disparity_px=max_disparity_px,
                              source=str(weights))
    load_state_dict_strict(model, state, source=str(weights))
    model.eval()
    return model, metadata
