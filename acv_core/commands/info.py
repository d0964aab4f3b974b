"""``acv-stereo info``: variants, parameter counts and the weights shipped for each."""

from __future__ import annotations

import argparse
import json
from typing import Any

from acv_core import __version__
from acv_core.full_refine import refinement_for
from acv_core.models import VARIANTS, build_model, count_parameters
from acv_core.weights import (
    WeightsMetadata,
    default_weights_path,
    full_refinement_state,
    load_weights,
)

__all__ = ['configure_parser', 'describe', 'run']


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--json', action='store_true', help='print one JSON object instead')


def _metadata_dict(metadata: WeightsMetadata | None) -> dict[str, Any] | None:
    if metadata is None:
        return None
    return {
        'variant': metadata.variant,
        'max_disparity_px': metadata.max_disparity_px,
        'training_data': metadata.training_data,
        'version': metadata.version,
        'extra': dict(metadata.extra),
    }


def describe() -> dict[str, Any]:
    """What ``info`` prints, as data: per variant its parameters and default weights."""
    variants: dict[str, Any] = {}
    for variant in VARIANTS:
        model = build_model(variant)
        path = default_weights_path(variant)
        state, metadata = load_weights(path, variant=variant) if path is not None else ({}, None)
        given = full_refinement_state(state)
        refinement = count_parameters(refinement_for(given)) if given else 0
        variants[variant] = {
            'parameters': count_parameters(model),
            'full_refinement_parameters': refinement,
            'default_max_disparity_px': int(model.max_disparity_px),
            'stride_px': int(model.stride),
            'default_weights': None if path is None else str(path),
            'metadata': _metadata_dict(metadata),
        }
    return {'version': __version__, 'variants': variants}


def run(args: argparse.Namespace) -> int:
    info = describe()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f'acv_core {info["version"]}')
    for variant, entry in info['variants'].items():
        print(
            f'{variant}: {entry["parameters"]:,} parameters, default max disparity '
            f'{entry["default_max_disparity_px"]} px, input stride {entry["stride_px"]} px'
        )
        if entry['default_weights'] is None:
            print('  default weights: none shipped')
            continue
        print(f'  default weights: {entry["default_weights"]}')
        if entry['full_refinement_parameters']:
            print(f'  with the full-resolution refinement: '
                  f'{entry["full_refinement_parameters"]:,} parameters more')
        meta = entry['metadata']
        if meta is None:
            print('  metadata: none')
            continue
        print(
            f'  trained at max disparity {meta["max_disparity_px"]} px on '
            f'{meta["training_data"]}, version {meta["version"]}'
        )
        for key, value in sorted(meta['extra'].items()):
            print(f'  {key}: {value}')
    return 0
