"""Export a network, with its full-resolution refinement, to ONNX or OpenVINO IR (and, by
:mod:`acv_core.inference.quantize`, to int8 ONNX).

The exported graph is the network's eval-mode forward over one disparity range, fixed in the
file, at one input size or, with ``dynamic_size``, at any (H and W free, named ``height`` and
``width``, multiples of the stride), both stated in its metadata (:func:`read_metadata`). A
dynamic-size graph is traced at :data:`DYNAMIC_TRACE_SIZE` and gives the fixed-size graph's
values at every size; ONNX Runtime (free-dimension overrides) and OpenVINO (``reshape``) fix
its size when they load it, and run it as fast as a fixed-size export:

========== ============= ====================================================================
 name       dtype, shape  meaning
========== ============= ====================================================================
 left       float32,      left view, RGB, ``(pixel / 255 - mean) / std`` with the ImageNet
            1x3xHxW       mean (0.485, 0.456, 0.406) and std (0.229, 0.224, 0.225), H and W
                          multiples of the network's stride (32), padded with zeros after
                          normalisation at the top and on the right
 right      float32,      the right view, the same way
            1x3xHxW
 disparity  float32,      left-view disparity in pixels of the (padded) input
            1xHxW
 confidence float32,      the network's confidence in [0, 1]
            1xHxW
========== ============= ====================================================================

:class:`acv_core.inference.session.StereoMatcher` (``backend='onnxruntime'`` or
``'openvino'``) does the padding, cropping, scaling and SGBM fusion around the exported
graph exactly as around the PyTorch network; :mod:`acv_core.inference.backends` caches the
exports. The cost volumes are traced in their export-friendly forms
(:func:`acv_core.nets.volumes.export_forms`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn

from acv_core import __version__
from acv_core.errors import InputError
from acv_core.nets.base import StereoNetwork
from acv_core.nets.builder import round_max_disparity
from acv_core.nets.heads import DisparityPrediction
from acv_core.nets.volumes import export_forms

__all__ = [
    'DYNAMIC_TRACE_SIZE',
    'EXPORT_FORMATS',
    'GRAPH_REVISION',
    'IMAGENET_MEAN',
    'IMAGENET_STD',
    'INPUT_NAMES',
    'METADATA_PREFIX',
    'OPSET',
    'OUTPUT_NAMES',
    'SIZE_DIMENSIONS',
    'ExportedNetwork',
    'export_metadata',
    'export_network',
    'export_onnx',
    'export_openvino',
    'export_via_onnx',
    'import_openvino',
    'normalised_input',
    'normalised_unit_input',
    'onnx_to_openvino',
    'openvino_core',
    'padded_size',
    'read_metadata',
    'state_fingerprint',
]

#: What ``acv-stereo export --format`` writes (``onnx-int8``: :mod:`acv_core.inference.quantize`).
EXPORT_FORMATS = ('onnx', 'openvino', 'onnx-int8')
#: The inputs' normalisation, the official code's (torchvision's ImageNet statistics, RGB
#: order): what StereoMatcher applies and every export expects.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
INPUT_NAMES = ('left', 'right')
OUTPUT_NAMES = ('disparity', 'confidence')
#: The names of a dynamic-size export's free dimensions (inputs 1x3xHxW, outputs 1xHxW).
SIZE_DIMENSIONS = ('height', 'width')
#: The size a dynamic-size export is traced at (any size runs the same graph).
DYNAMIC_TRACE_SIZE = (128, 256)
#: ONNX opset of the exports (GridSample needs 16).
OPSET = 17
#: The exported graph's revision, in the cache's file names and the metadata: raised when a
#: change of the graph a network exports as matters to how it runs (its speed, not only its
#: values), so that cached exports of an older form are made afresh. 2: the refinement's
#: correlations of every view in one tensor; 3: its warped views in one sampling too, and
#: the attention logits upsampled separably; 4: the refinement's softmax-weighted sum of its
#: candidates spelled out (no planar reorder of its logits in OpenVINO).
GRAPH_REVISION = 4
#: Prefix of the metadata keys (ONNX ``metadata_props``, OpenVINO ``rt_info``).
METADATA_PREFIX = 'acv_'


class ExportedNetwork(nn.Module):
    """``forward(left, right) -> (disparity, confidence)`` of an eval-mode network at a fixed
    disparity range: the graph the exports hold."""

    def __init__(self, network: StereoNetwork, max_disparity_px: int) -> None:
        super().__init__()
        self.network = network
        self.max_disparity_px = round_max_disparity(network.variant, max_disparity_px)

    def forward(self, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
        prediction = self.network(left, right, max_disparity_px=self.max_disparity_px)
        if not isinstance(prediction, DisparityPrediction):
            raise InputError('export needs an eval-mode network')
        return prediction.disparity.float(), prediction.confidence.float()


def normalised_input(image: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
    """uint8 (H, W, 3) RGB -> float32 (3, H, W), ``(pixel / 255 - mean) / std``: one view as
    an export takes it (add the batch axis), as the network is trained on."""
    return normalised_unit_input(np.asarray(image, np.float32) / np.float32(255.0))


def normalised_unit_input(image: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """:func:`normalised_input` of a float32 (H, W, 3) RGB view already in [0, 1] (as the
    training augmentation leaves it)."""
    x = (image - np.asarray(IMAGENET_MEAN, np.float32)) / np.asarray(IMAGENET_STD, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def padded_size(network: nn.Module, height: int, width: int) -> tuple[int, int]:
    """The size the network runs at for an image of ``height`` x ``width``: the next
    multiples of its stride (:func:`acv_core.nets.builder.run_network` pads to it)."""
    stride = int(getattr(network, 'stride', 1))
    if height < 32 or width < 32:
        raise InputError(f'export size must be at least 32 x 32, got {height} x {width}')
    return -(-height // stride) * stride, -(-width // stride) * stride


def state_fingerprint(network: nn.Module) -> str:
    """SHA-256 of a network's state dict (names, dtypes, shapes and values): the weights'
    identity in the export cache, whatever file (or none) they came from."""
    digest = hashlib.sha256()
    for name, tensor in sorted(network.state_dict().items()):
        data = tensor.detach().cpu().contiguous().reshape(-1)
        digest.update(f'{name}:{data.dtype}:{tuple(data.shape)};'.encode())
        digest.update(data.view(torch.uint8).numpy().tobytes() if data.numel() else b'')
    return digest.hexdigest()


def export_metadata(network: StereoNetwork, height: int, width: int, max_disparity_px: int,
                    *, fmt: str, extra: Mapping[str, str] | None = None,
                    dynamic_size: bool = False) -> dict[str, str]:
    """The metadata an export carries (all strings, keys without :data:`METADATA_PREFIX`);
    a dynamic-size one has ``height`` and ``width`` ``dynamic`` and the size it was traced
    at as ``traced_size``."""
    size = ({'height': 'dynamic', 'width': 'dynamic', 'traced_size': f'{height}x{width}'}
            if dynamic_size else {'height': str(height), 'width': str(width)})
    return {
        'variant': network.variant,
        **size,
        'max_disparity_px': str(max_disparity_px),
        'stride': str(network.stride),
        'full_refinement': str(getattr(network, 'refine_full', None) is not None).lower(),
        'weights_sha256': state_fingerprint(network),
        'inputs': json.dumps({name: 'float32 1x3xHxW, RGB, (pixel/255 - ImageNet mean) / std'
                              for name in INPUT_NAMES}),
        'outputs': json.dumps({'disparity': 'float32 1xHxW, px', 'confidence': 'float32 1xHxW'}),
        'format': fmt,
        'graph_revision': str(GRAPH_REVISION),
        'acv_core': __version__,
        'torch': torch.__version__,
        **dict(extra or {}),
    }


def _check_network(network: nn.Module) -> StereoNetwork:
    if not isinstance(network, StereoNetwork):
        raise InputError(f'export: expected an acv_core network, got {type(network).__name__}')
    return network


def _example(height: int, width: int) -> tuple[Tensor, Tensor]:
    generator = torch.Generator().manual_seed(0)
    left = torch.randn(1, 3, height, width, generator=generator)
    return left, torch.roll(left, shifts=-4, dims=3)


def export_onnx(network: nn.Module, output: str | os.PathLike[str], *, height: int,
                width: int, max_disparity_px: int,
                extra: Mapping[str, str] | None = None,
                dynamic_size: bool = False) -> dict[str, str]:
    """Write the network as ONNX at ``height`` x ``width`` (rounded up to its stride) over
    ``max_disparity_px`` (rounded up to its step); ``dynamic_size``: at any size, traced at
    that one (module docstring). Return the metadata written."""
    import onnx

    net = _check_network(network)
    height, width = padded_size(net, height, width)
    disparity = round_max_disparity(net.variant, max_disparity_px)
    was_training = net.training
    net.eval()
    wrapper = ExportedNetwork(net, disparity).eval()
    target = Path(output)
    target.parent.mkdir(parents=True, exist_ok=True)
    metadata = export_metadata(net, height, width, disparity, fmt='onnx', extra=extra,
                               dynamic_size=dynamic_size)
    axes = ({name: {2: SIZE_DIMENSIONS[0], 3: SIZE_DIMENSIONS[1]} for name in INPUT_NAMES}
            | {name: {1: SIZE_DIMENSIONS[0], 2: SIZE_DIMENSIONS[1]} for name in OUTPUT_NAMES}
            if dynamic_size else None)
    handle, tmp_name = tempfile.mkstemp(suffix='.onnx', dir=target.parent)
    os.close(handle)
    tmp = Path(tmp_name)
    try:
        with torch.no_grad(), export_forms(), warnings.catch_warnings():
            warnings.simplefilter('ignore')
            torch.onnx.export(wrapper, _example(height, width), str(tmp), dynamo=False,
                              opset_version=OPSET, input_names=list(INPUT_NAMES),
                              output_names=list(OUTPUT_NAMES), do_constant_folding=True,
                              dynamic_axes=axes)
        model = onnx.load(str(tmp))
        for key, value in metadata.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = METADATA_PREFIX + key, value
        onnx.save(model, str(tmp))
        tmp.chmod(0o644)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
        net.train(was_training)
    return metadata


def export_openvino(network: nn.Module, output: str | os.PathLike[str], *, height: int,
                    width: int, max_disparity_px: int,
                    extra: Mapping[str, str] | None = None,
                    dynamic_size: bool = False) -> dict[str, str]:
    """Write the network as OpenVINO IR (``output`` ``.xml`` and its ``.bin``), full fp32
    weights, by way of the ONNX export (``dynamic_size`` as there); return the metadata
    written."""

    net = _check_network(network)
    if Path(output).suffix != '.xml':
        raise InputError(f'an OpenVINO model is an .xml file (and its .bin): got {output}')
    return export_via_onnx(net, output, onnx_to_openvino, height=height, width=width,
                           max_disparity_px=max_disparity_px, extra=extra,
                           dynamic_size=dynamic_size)


def export_via_onnx(network: nn.Module, output: str | os.PathLike[str],
                    convert: Callable[[Path, Path], dict[str, str]], *, height: int, width: int,
                    max_disparity_px: int, extra: Mapping[str, str] | None = None,
                    dynamic_size: bool = False) -> dict[str, str]:
    """:func:`export_onnx` to a temporary file beside ``output``, then ``convert(onnx_file,
    output)`` (:func:`onnx_to_openvino`, the int8 quantisation); return its metadata."""
    target = Path(output)
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp_dir:
        onnx_file = Path(tmp_dir) / 'network.onnx'
        export_onnx(network, onnx_file, height=height, width=width,
                    max_disparity_px=max_disparity_px, extra=extra, dynamic_size=dynamic_size)
        return convert(onnx_file, target)


def import_openvino() -> Any:
    """The ``openvino`` module, with its usage telemetry switched off first.

    OpenVINO's model converter reports usage over the network unless a consent file says
    otherwise or ``OPENVINO_TELEMETRY_OPTOUT=1``; nothing of this package may send traffic off
    the machine, so the variable is set before the import, whatever it was.
    """
    os.environ['OPENVINO_TELEMETRY_OPTOUT'] = '1'
    import openvino

    return openvino


@functools.cache
def openvino_core() -> Any:
    """The process's one ``openvino.Core``, made on first use and kept until the process ends.

    OpenVINO's CPU plugin gives the main thread an alternate signal stack of its own for each
    Core that compiles a model, and a Core, as it goes, puts back the stack it found only if
    its own is still the current one. Two Cores that go in the order they came (a session
    replaced by one for a new size, then that one too) leave the thread with freed memory as
    its signal stack; Python runs its signal handlers on that stack, so the next Ctrl-C or
    SIGTERM ended the process with a segmentation fault. One Core for the process's life
    keeps the stack valid (``test/test_export.py``)."""
    return import_openvino().Core()


def onnx_to_openvino(onnx_file: str | os.PathLike[str],
                     output: str | os.PathLike[str]) -> dict[str, str]:
    """Convert an export of :func:`export_onnx` to OpenVINO IR (fp32 weights, its metadata
    kept, ``format`` set to ``openvino``); return the metadata."""
    ov = import_openvino()

    target = Path(output)
    metadata = {**read_metadata(onnx_file), 'format': 'openvino'}
    model = ov.convert_model(str(onnx_file))
    for key, value in metadata.items():
        model.set_rt_info(value, ['acv', key])
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp_dir:
        tmp_xml = Path(tmp_dir) / 'network.xml'
        ov.save_model(model, str(tmp_xml), compress_to_fp16=False)
        os.replace(tmp_xml.with_suffix('.bin'), target.with_suffix('.bin'))
        os.replace(tmp_xml, target)
    return metadata


def export_network(network: nn.Module, output: str | os.PathLike[str], *, fmt: str,
                   height: int, width: int, max_disparity_px: int,
                   extra: Mapping[str, str] | None = None,
                   dynamic_size: bool = False) -> dict[str, str]:
    """:func:`export_onnx` or :func:`export_openvino` by ``fmt`` (``onnx-int8``:
    :func:`acv_core.inference.quantize.export_int8`)."""
    if fmt == 'onnx':
        return export_onnx(network, output, height=height, width=width,
                           max_disparity_px=max_disparity_px, extra=extra,
                           dynamic_size=dynamic_size)
    if fmt == 'openvino':
        return export_openvino(network, output, height=height, width=width,
                               max_disparity_px=max_disparity_px, extra=extra,
                               dynamic_size=dynamic_size)
    if fmt == 'onnx-int8':
        raise InputError("export format 'onnx-int8': acv_core.inference.quantize.export_int8 "
                         'writes it')
    raise InputError(f'unknown export format {fmt!r}: expected one of {EXPORT_FORMATS}')


def read_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """The metadata of an export (keys without :data:`METADATA_PREFIX`)."""
    file = Path(path)
    found: dict[str, Any] = {}
    if file.suffix == '.onnx':
        import onnx

        model = onnx.load(str(file), load_external_data=False)
        found = {p.key[len(METADATA_PREFIX):]: p.value for p in model.metadata_props
                 if p.key.startswith(METADATA_PREFIX)}
    elif file.suffix == '.xml':
        info = openvino_core().read_model(str(file)).get_rt_info()
        section = next((value for key, value in info.items() if key == 'acv'), None)
        if section is not None:
            found = ({key: value.astype(str) if hasattr(value, 'astype') else value
                      for key, value in section.items()} if isinstance(section, dict) else {})
    else:
        raise InputError(f'not an ONNX (.onnx) or OpenVINO (.xml) file: {file}')
    return {str(k): str(v) for k, v in found.items()}
