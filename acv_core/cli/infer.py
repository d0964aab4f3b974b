"""``acv-stereo infer LEFT RIGHT --output OUT``: disparity of one rectified stereo pair.

The output format follows the file name: ``.npy`` (float32 H x W), ``.pfm`` or ``.png``
(KITTI: uint16, disparity x 256); invalid pixels are 0 in all three. ``--color`` also
writes a colour-mapped picture (invalid pixels black).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from acv_core.datasets.files import DISPARITY_SUFFIXES, read_image, write_color, write_disparity
from acv_core.errors import InputError
from acv_core.inference.backends import BACKENDS
from acv_core.inference.session import PRECISIONS, StereoMatcher

__all__ = [
    'configure_parser',
    'run',
]

VARIANT_CHOICES = ('acvnet_fast', 'acvnet')
COLOR_SUFFIXES = ('.png', '.jpg', '.jpeg', '.bmp', '.tif', '.tiff')


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('left', type=Path, help='left (reference) image of a rectified pair')
    parser.add_argument('right', type=Path, help='right image of the pair')
    parser.add_argument(
        '--output',
        '-o',
        type=Path,
        required=True,
        help='disparity file: .npy (float32), .pfm or .png (KITTI uint16, disparity x 256)',
    )
    parser.add_argument(
        '--model', choices=VARIANT_CHOICES, default='acvnet_fast', help='network variant'
    )
    parser.add_argument(
        '--weights',
        type=Path,
        default=None,
        help='weights: .safetensors or an official .ckpt/.pth/.tar/.pt '
        '(default: the weights shipped for --model)',
    )
    parser.add_argument(
        '--max-disparity',
        type=int,
        default=192,
        metavar='PX',
        help='largest disparity to search, in input pixels (default: 192)',
    )
    parser.add_argument(
        '--device', default='auto', help="'auto' (default), 'cpu', 'cuda' or 'cuda:N'"
    )
    parser.add_argument(
        '--precision', choices=PRECISIONS, default='auto', help='arithmetic (default: auto)'
    )
    parser.add_argument(
        '--input-scale',
        type=float,
        default=1.0,
        metavar='S',
        help='run the network on images resized by S in (0, 2]: below 1 faster, above 1 '
        'finer disparities where they lie well below 192 px (default: 1)',
    )
    parser.add_argument(
        '--color', type=Path, default=None, metavar='IMAGE', help='also write a colour picture'
    )
    parser.add_argument(
        '--threads', type=int, default=None, help='CPU threads for PyTorch (default: all)'
    )
    parser.add_argument('--backend', choices=BACKENDS, default='torch',
                        help="where the network's forward runs: torch (default), onnxruntime, "
                             'openvino, their int8 forms or auto (the fastest installed; '
                             'exports are cached: docs/performance.md)')
    parser.add_argument(
        '--no-sgbm-fusion', action='store_true',
        help="the network alone, without the choice of SGBM's disparity the weights may hold",
    )


def _check_output_paths(args: argparse.Namespace) -> None:
    """Fail before the network runs when an output cannot be written."""
    output: Path = args.output
    if output.suffix.lower() not in DISPARITY_SUFFIXES:
        raise InputError(
            f'--output {output}: unsupported format {output.suffix or "(none)"!r}; '
            f'use {", ".join(DISPARITY_SUFFIXES)}'
        )
    targets = [output]
    if args.color is not None:
        if args.color.suffix.lower() not in COLOR_SUFFIXES:
            raise InputError(
                f'--color {args.color}: unsupported image format {args.color.suffix!r}; '
                f'use {", ".join(COLOR_SUFFIXES)}'
            )
        targets.append(args.color)
    for target in targets:
        folder = target.parent
        if not folder.is_dir():
            raise InputError(f'cannot write {target}: folder {folder} does not exist')


def run(args: argparse.Namespace) -> int:
    _check_output_paths(args)
    left = read_image(args.left)
    right = read_image(args.right)
    matcher = StereoMatcher(
        args.model,
        weights=args.weights,
        device=args.device,
        precision=args.precision,
        max_disparity_px=args.max_disparity,
        input_scale=args.input_scale,
        threads=args.threads,
        sgbm_fusion=not args.no_sgbm_fusion,
        backend=args.backend,
    )
    result = matcher.match(left, right, color_order='rgb')
    beyond = matcher.beyond_trained_range(args.max_disparity)
    if beyond is not None:  # after the match, so that an error stays the only line
        print(f'warning: {beyond}', file=sys.stderr)
    write_disparity(args.output, result.disparity, result.valid)
    if args.color is not None:
        write_color(args.color, result.disparity, result.valid)
    valid_pct = 100.0 * float(result.valid.mean())
    shown = result.disparity[result.valid]
    span = f'{shown.min():.1f}-{shown.max():.1f} px' if shown.size else 'no valid pixel'
    height, width = result.disparity.shape
    sgbm_share = ('' if matcher.fusion is None else
                  f', SGBM kept at {100.0 * result.sgbm_pixels / result.valid.size:.1f} %')
    print(
        f'{args.output}: {width}x{height} disparity {span}, {valid_pct:.1f} % valid, '
        f'max disparity {result.max_disparity_px:g} px (network over '
        f'{result.network_max_disparity_px:g} px), '
        f'{matcher.variant} on {matcher.device} ({matcher.precision}) with {matcher.backend}'
        f'{sgbm_share} in {result.inference_ms:.0f} ms'
    )
    return 0
