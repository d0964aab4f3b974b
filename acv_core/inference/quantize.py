"""int8 exports: ONNX Runtime's static post-training quantisation of an ONNX export.

The ``onnxruntime-int8`` backend (:mod:`acv_core.inference.backends`) runs the network's
convolutions and matrix products in int8 (QDQ format: uint8 activations with per-tensor
scales, symmetric int8 ones where a transposed convolution reads values of either sign
(:func:`signed_transposed_inputs`), int8 weights with per-channel scales, 7-bit ranges so
that AVX2's ``vpmaddubsw`` cannot saturate), the rest in fp32. The scales are calibrated by
running the fp32 export on :data:`CALIBRATION_SCENES` synthetic scenes of the training
distribution (seeds from :data:`CALIBRATION_SEED`; the validation set's start at 2**40) at
the export's disparity range and its own size, or for a dynamic-size export (what the
backends run: one int8 file for every image size) at :data:`DYNAMIC_CALIBRATION_SIZE`,
min-max over each tensor. The layers whose int8 rounding cost the most accuracy stay fp32:
the first convolutions of the feature trunk (:data:`FP32_LAYERS`), which see the images
themselves, and every grouped convolution (the depthwise adaptive patch matching of the
correlation volume, whose small values int8 scales round away); so do the windowed
attention's products of two activations, which OpenVINO runs in f32 anyway
(:func:`fp32_nodes`). Measured on 4 synthetic-val pairs at 256x512 against the fp32 export
(EPE / bad-3 change, time): all quantised +0.54 px / +1.3 points, 0.64x; refinement and
classifiers also fp32 +0.54 / +1.1, 0.70x; grouped convolutions fp32 +0.50 / +1.0, 0.74x;
these two kept fp32 +0.01 / +0.5, 0.66x (the time against the fp32 export's, one process, on
the CPU above).

Run by ONNX Runtime (``onnxruntime-int8``) it is an option, not a default
(docs/performance.md#int8): on a 2-core Zen 4 (AVX-512 VNNI) it took 0.72-0.76x the fp32 ONNX
Runtime backend's time (about OpenVINO fp32's), and the whole output stayed within 0.01 px of
fp32 on the real validation sets but lost 0.09 px EPE and 0.50 points of bad-3 on
synthetic-val, beyond the bar a default needs. Run by OpenVINO (``openvino-int8``) the same
file took 0.6x OpenVINO f32's time and stayed within 0.04 px and 0.2 points on every set
(calibrated at 256x512 and run at each set's size), and ``auto`` picks it on x86 CPUs with
AVX2 or int8 dot products. The quantisation itself needs memory in proportion to the
calibration size (:data:`QUANTIZATION_BYTES_PER_PIXEL`: 3.3 GB at 256x512, 11.7 GB at
384x1248) and refuses where that is not available (:func:`check_quantization_memory`).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from acv_core.errors import InputError

__all__ = [
    'CALIBRATION_SCENES',
    'CALIBRATION_SEED',
    'DYNAMIC_CALIBRATION_SIZE',
    'FP32_LAYERS',
    'QUANTIZATION_BYTES_PER_PIXEL',
    'QUANTIZATION_RECIPE',
    'available_memory_bytes',
    'calibration_inputs',
    'calibration_size',
    'check_quantization_memory',
    'export_int8',
    'fp32_nodes',
    'quantize_int8',
    'signed_transposed_inputs',
]

#: Synthetic scenes the scales are calibrated on.
CALIBRATION_SCENES = 6
#: Seed of the first calibration scene.
CALIBRATION_SEED = 900_000
#: Module paths (in the exported graph's node names) whose layers stay fp32; grouped
#: convolutions and the attention's products of two activations stay fp32 too
#: (:func:`fp32_nodes`).
FP32_LAYERS = ('feature_extraction/firstconv',)
#: The size a dynamic-size export is calibrated at: the synthetic validation scenes' (the
#: scales are per tensor, so they carry to other sizes: at 384x1248 on KITTI val the whole
#: output was within 0.001 px of a file calibrated at that size; docs/performance.md#int8),
#: and a fifth of the memory 384x1248 would take.
DYNAMIC_CALIBRATION_SIZE = (256, 512)
#: Names the recipe in the cached file's name and metadata: a change of it quantises afresh
#: (``t8``: the signed inputs of transposed convolutions in symmetric int8; ``a32``: the
#: attention's activation products fp32).
QUANTIZATION_RECIPE = f'qdq-u8s8-minmax-c{CALIBRATION_SCENES}-f1g-t8-a32'
#: Memory the export and quantisation take per pixel of the padded size, beyond the process's
#: own: peaks of 3.6, 7.6 and 11.7 GB resident at 192x640, 480x640 and 384x1248 (2026-12-24),
#: 0.8 GB and 23 kB a pixel.
QUANTIZATION_BYTES_PER_PIXEL = 23_000
_MEMINFO = Path('/proc/meminfo')

def _grouped(node: Any) -> bool:
    """A convolution with more than one group."""
    return node.op_type in ('Conv', 'ConvTranspose') and any(
        attribute.name == 'group' and attribute.i > 1 for attribute in node.attribute)


def fp32_nodes(graph: Any) -> list[str]:
    """The names of the nodes of an fp32 export's graph that stay fp32: those of
    :data:`FP32_LAYERS`, the grouped convolutions, and the matrix products of two activations
    (the windowed attention's ``q k^T`` and its weights times ``v``; the projections, whose
    second operand is a weight, are quantised). OpenVINO runs those products in f32 whatever
    their form, so quantised they only added the rounding of their inputs and outputs: 80 ms
    of its int8 forward at 384x1248."""
    weights = {initializer.name for initializer in graph.initializer}
    weights |= {output for node in graph.node if node.op_type == 'Constant'
                for output in node.output}
    return [node.name for node in graph.node
            if any(f'/{layer}/' in node.name for layer in FP32_LAYERS) or _grouped(node)
            or (node.op_type == 'MatMul' and not weights & set(node.input))]


def signed_transposed_inputs(graph: Any) -> list[str]:
    """The inputs of the graph's transposed convolutions that no ReLU makes (so they take
    either sign): quantised symmetric int8 (zero point 0), not uint8 about a zero point,
    because OpenVINO's CPU plugin runs a transposed convolution in int8 only without an input
    zero point (with one it ran the largest, 82 ms at 384x1248, in f32)."""
    made_by = {output: node.op_type for node in graph.node for output in node.output}
    return sorted({node.input[0] for node in graph.node
                   if node.op_type == 'ConvTranspose' and not _grouped(node)
                   and made_by.get(node.input[0]) != 'Relu'})


def calibration_inputs(height: int, width: int, max_disparity_px: int, *,
                       scenes: int = CALIBRATION_SCENES) -> Iterator[dict[str, np.ndarray]]:
    """The export's inputs (``left``, ``right``) for each calibration scene."""
    from acv_core.datasets.synthetic import generate_pair
    from acv_core.inference.export import INPUT_NAMES, normalised_input

    for index in range(scenes):
        pair = generate_pair(CALIBRATION_SEED + index, height=height, width=width,
                             max_disparity_px=float(max_disparity_px))
        yield {INPUT_NAMES[0]: normalised_input(pair.left)[None],
               INPUT_NAMES[1]: normalised_input(pair.right)[None]}


def calibration_size(metadata: Mapping[str, str], *, source: str = 'the export'
                     ) -> tuple[int, int]:
    """The size an export's int8 form is calibrated at: its own, or for a dynamic-size one
    :data:`DYNAMIC_CALIBRATION_SIZE`. InputError for metadata without a size."""
    if metadata.get('height') == 'dynamic':
        return DYNAMIC_CALIBRATION_SIZE
    try:
        return int(metadata['height']), int(metadata['width'])
    except (KeyError, ValueError):
        raise InputError(f'{source}: not an export of acv-stereo (no size in its '
                         'metadata)') from None


def quantize_int8(onnx_file: str | os.PathLike[str], output: str | os.PathLike[str], *,
                  scenes: int = CALIBRATION_SCENES) -> dict[str, str]:
    """Write the int8 form of an fp32 export of :func:`~acv_core.inference.export.export_onnx`
    to ``output`` (its metadata kept, ``format`` set to ``onnx-int8``, the recipe and the
    calibration size added), calibrated at :func:`calibration_size`; return the metadata.
    InputError first where the memory that takes is not available
    (:func:`check_quantization_memory`)."""
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from acv_core.inference.export import METADATA_PREFIX, read_metadata

    if scenes < 1:
        raise InputError(f'int8 calibration needs at least one scene, got {scenes}')
    metadata = read_metadata(onnx_file)
    height, width = calibration_size(metadata, source=str(onnx_file))
    try:
        max_disparity_px = int(metadata['max_disparity_px'])
    except (KeyError, ValueError):
        raise InputError(f'{onnx_file}: not an export of acv-stereo (no range in its '
                         'metadata)') from None
    check_quantization_memory(height, width)

    class _Scenes(CalibrationDataReader):  # type: ignore[misc]
        def __init__(self) -> None:
            self._inputs = calibration_inputs(height, width, max_disparity_px, scenes=scenes)

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self._inputs, None)

    target = Path(output)
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp_dir:
        prepared = Path(tmp_dir) / 'prepared.onnx'
        quant_pre_process(str(onnx_file), str(prepared), skip_symbolic_shape=True)
        graph = onnx.load(str(prepared), load_external_data=False).graph
        kept = fp32_nodes(graph)
        quantized = Path(tmp_dir) / 'int8.onnx'
        signed = {name: [{'quant_type': QuantType.QInt8, 'symmetric': True}]
                  for name in signed_transposed_inputs(graph)}
        quantize_static(str(prepared), str(quantized), _Scenes(),
                        quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, per_channel=True, reduce_range=True,
                        op_types_to_quantize=['Conv', 'ConvTranspose', 'MatMul'],
                        nodes_to_exclude=kept,
                        extra_options={'TensorQuantOverrides': signed} if signed else None)
        model = onnx.load(str(quantized))
        metadata = {**metadata, 'format': 'onnx-int8', 'quantization': QUANTIZATION_RECIPE,
                    'calibration_size': f'{height}x{width}'}
        del model.metadata_props[:]
        for key, value in metadata.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = METADATA_PREFIX + key, value
        finished = Path(tmp_dir) / 'final.onnx'
        onnx.save(model, str(finished))
        finished.chmod(0o644)
        os.replace(finished, target)
    return metadata


def available_memory_bytes(meminfo: Path | None = None) -> int | None:
    """The memory the kernel says new work can have without swapping (``MemAvailable``);
    None where that cannot be read (``meminfo``: default ``/proc/meminfo``)."""
    try:
        text = (meminfo or _MEMINFO).read_text(encoding='ascii', errors='replace')
    except OSError:
        return None
    for line in text.splitlines():
        name, _, value = line.partition(':')
        if name == 'MemAvailable' and value.split() and value.split()[0].isdigit():
            return int(value.split()[0]) * 1024
    return None


def check_quantization_memory(height: int, width: int, *, meminfo: Path | None = None) -> None:
    """InputError, before any work, where quantising at ``height`` x ``width`` would need
    more memory than is available (:data:`QUANTIZATION_BYTES_PER_PIXEL`): the process would
    otherwise be ended by the kernel part way."""
    needed = QUANTIZATION_BYTES_PER_PIXEL * height * width
    available = available_memory_bytes(meminfo)
    if available is not None and needed > available:
        raise InputError(f'int8 quantisation at {height}x{width} needs about {needed / 1e9:.1f} '
                         f'GB of memory and {available / 1e9:.1f} GB is available: use backend '
                         'openvino (or onnxruntime), or copy in the cached int8 file from a '
                         'machine with more memory')


def export_int8(network: Any, output: str | os.PathLike[str], *, height: int, width: int,
                max_disparity_px: int, extra: dict[str, str] | None = None,
                dynamic_size: bool = False) -> dict[str, str]:
    """:func:`~acv_core.inference.export.export_onnx` to a temporary file (``dynamic_size``:
    any size, traced at ``height`` x ``width``), then :func:`quantize_int8` of it to
    ``output``; return the metadata written (InputError where the quantisation's memory is
    not available: :func:`quantize_int8`)."""
    from acv_core.inference.export import export_via_onnx

    return export_via_onnx(network, output, quantize_int8, height=height, width=width,
                           max_disparity_px=max_disparity_px, extra=extra,
                           dynamic_size=dynamic_size)
