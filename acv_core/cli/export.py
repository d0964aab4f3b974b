"""``acv-stereo export --format onnx|openvino|onnx-int8 --output FILE``: the network, with its
full-resolution refinement, as an ONNX or OpenVINO IR file at one image size (or, with
``--dynamic-size``, any) and one disparity range (:mod:`acv_core.inference.export`, which
documents its inputs and outputs), or as ONNX quantised to int8
(:mod:`acv_core.inference.quantize`, calibrated on synthetic scenes at its one size, or for
``--dynamic-size`` at 256x512).

The size is rounded up to the network's stride (32) and the range to the one the weights run
at for the requested maximum
(:meth:`~acv_core.inference.session.StereoMatcher.network_disparity_px`), both written
to the file's metadata. The SGBM fusion stays outside the file: it needs OpenCV SGBM
(``StereoMatcher(backend=...)`` applies it around the exported forward).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from acv_core.errors import InputError
from acv_core.inference.export import (
    DYNAMIC_TRACE_SIZE,
    EXPORT_FORMATS,
    export_network,
    padded_size,
)
from acv_core.inference.session import StereoMatcher
from acv_core.nets.builder import VARIANTS, round_max_disparity

__all__ = [
    'configure_parser',
    'run',
]


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--format', choices=EXPORT_FORMATS, required=True,
                        help='onnx (.onnx), openvino (IR: .xml and .bin) or onnx-int8 (.onnx, '
                             'quantised: faster, less accurate)')
    parser.add_argument('--output', '-o', type=Path, required=True, help='file to write')
    parser.add_argument('--model', choices=VARIANTS, default='acvnet_fast', help='network')
    parser.add_argument('--weights', type=Path, default=None,
                        help='weights file (default: the shipped weights of --model)')
    parser.add_argument('--height', type=int, default=None, help='image height (384)')
    parser.add_argument('--width', type=int, default=None, help='image width (1248)')
    parser.add_argument('--dynamic-size', action='store_true',
                        help='any image size (H and W multiples of 32, free dimensions '
                             '"height" and "width"); onnx and openvino only')
    parser.add_argument('--max-disparity', type=int, default=192, metavar='PX',
                        help='requested maximum disparity in px (192)')


def run(args: argparse.Namespace) -> int:
    suffix = '.xml' if args.format == 'openvino' else '.onnx'
    output: Path = args.output
    if output.suffix != suffix:
        raise InputError(f'--output {output}: a {args.format} model is a {suffix} file')
    if not output.parent.is_dir():
        raise InputError(f'cannot write {output}: folder {output.parent} does not exist')
    if args.dynamic_size and (args.height is not None or args.width is not None):
        raise InputError('--dynamic-size exports every size: leave out --height and --width')
    matcher = StereoMatcher(args.model, weights=args.weights, device='cpu', precision='fp32',
                            max_disparity_px=args.max_disparity, optimize=False,
                            sgbm_fusion=False)
    if args.dynamic_size:
        height, width = DYNAMIC_TRACE_SIZE
    else:
        height, width = padded_size(matcher.model, args.height or 384, args.width or 1248)
    disparity = round_max_disparity(matcher.variant,
                                    matcher.network_disparity_px(args.max_disparity))
    extra = {'requested_max_disparity_px': str(args.max_disparity)}
    if matcher.metadata is not None:
        extra['weights_version'] = matcher.metadata.version
    if args.format == 'onnx-int8':
        from acv_core.inference.quantize import export_int8

        export_int8(matcher.model, output, height=height, width=width,
                    max_disparity_px=disparity, extra=extra, dynamic_size=args.dynamic_size)
    else:
        export_network(matcher.model, output, fmt=args.format, height=height, width=width,
                       max_disparity_px=disparity, extra=extra, dynamic_size=args.dynamic_size)
    size = 'HxW' if args.dynamic_size else f'{height}x{width}'
    multiples = ' (H, W multiples of 32)' if args.dynamic_size else ''
    print(f'{output}: {matcher.variant} ({args.format}), inputs left/right float32 '
          f'1x3x{size}{multiples} (ImageNet-normalised RGB), outputs disparity/confidence '
          f'1x{size}, over {disparity} px')
    return 0
