"""``acv-stereo info``: variants, parameter counts and the weights shipped for each."""

from __future__ import annotations

import argparse
import json
from typing import Any

from acv_core import __version__
from acv_core.inference.fusion import METADATA_KEY as FUSION_METADATA_KEY
from acv_core.inference.fusion import SgbmFusion
from acv_core.inference.weights import (
    AGGREGATION_REMOVED_KEY,
    WeightsMetadata,
    default_weights_path,
    full_refinement_state,
    half_aggregation_for,
    load_weights,
    refinement_steps_of,
)
from acv_core.nets.builder import VARIANTS, build_model, count_parameters
from acv_core.nets.refinement import refinement_for

__all__ = [
    'TITLES',
    'configure_parser',
    'describe',
    'run',
    'summary_lines',
]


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
        path = default_weights_path(variant)
        state, metadata = load_weights(path, variant=variant) if path is not None else ({}, None)
        aggregation = half_aggregation_for(variant, state)  # the one the shipped weights build
        model = build_model(variant, half_aggregation=aggregation)
        given = full_refinement_state(state)
        refinement = count_parameters(refinement_for(given)) if given else 0
        variants[variant] = {
            'parameters': count_parameters(model),
            'half_aggregation': aggregation,
            'full_refinement_parameters': refinement,
            'default_max_disparity_px': int(model.max_disparity_px),
            'stride_px': int(model.stride),
            'default_weights': None if path is None else str(path),
            'metadata': _metadata_dict(metadata),
        }
    return {'version': __version__, 'variants': variants}


#: The paper each variant is from, for the summary.
TITLES = {
    'acvnet_fast': "ACVNet-Fast (Xu et al., CVPR 2022), this package's own implementation",
    'acvnet': 'ACVNet (Xu et al., CVPR 2022), loads the official checkpoints',
}
_LABEL_WIDTH = 17


def _refinement_steps(version: str, recipe: dict[str, Any]) -> str | None:
    """How long the refinement was trained: the total its version counts (``+fullres<N>``,
    which a continued run adds to) and, for a continuation, its last run's share."""
    last = recipe.get('steps')
    total = refinement_steps_of(version)[1]
    if total is None:
        return None if not last else f'refinement {int(last):,} steps'
    text = f'refinement {total:,} steps'
    if last and recipe.get('init_refinement') and int(last) < total:
        text += f' (the last {int(last):,} continuing {recipe["init_refinement"]})'
    return text


def _json_field(extra: dict[str, str], key: str) -> dict[str, Any]:
    try:
        value = json.loads(extra.get(key, '{}'))
    except json.JSONDecodeError:
        return {}
    return value if isinstance(value, dict) else {}


def _figures(values: dict[str, Any], suffix: str = '', prefix: str = '') -> str | None:
    """``EPE 5.02 px, D1 24.6 %, bad-3 24.9 %`` from validation keys
    (``val_<prefix>epe<suffix>``...)."""
    parts = []
    for key, label, unit in (('epe', 'EPE', ' px'), ('d1', 'D1', ' %'), ('bad3', 'bad-3', ' %')):
        value = values.get(f'val_{prefix}{key}{suffix}')
        if value is not None:
            parts.append(f'{label} {float(value):.2f}{unit}')
    return ', '.join(parts) or None


def summary_lines(variant: str, entry: dict[str, Any]) -> list[str]:
    """The human summary of one network: parameters, shipped weights, training data and
    ranges, validation figures (``info --json`` holds everything, raw)."""

    def row(label: str, text: str) -> str:
        return f'  {label:<{_LABEL_WIDTH}}{text}'

    lines = [f'{variant}: {TITLES.get(variant, variant)}']
    params = f'{entry["parameters"]:,}'
    if not entry.get('half_aggregation', True):
        params += ' (without the half-resolution aggregation)'
    if entry['full_refinement_parameters']:
        params += f' + {entry["full_refinement_parameters"]:,} in the full-resolution refinement'
    lines.append(row('parameters', params))
    lines.append(row('input', f'any size (padded to a multiple of {entry["stride_px"]} px); max '
                              f'disparity {entry["default_max_disparity_px"]} px by default'))
    meta = entry['metadata']
    if entry['default_weights'] is None:
        lines.append(row('shipped weights', 'none (give --weights, e.g. an official checkpoint)'))
        return lines
    if meta is None:
        lines.append(row('shipped weights', f'{entry["default_weights"]} (no metadata)'))
        return lines
    extra: dict[str, str] = meta['extra']
    lines.append(row('shipped weights', str(meta['version'])))
    lines.append(row('', str(entry['default_weights'])))
    lines.append(row('training data', str(meta['training_data'])))
    for key in ('licence', 'license', 'data_licence'):
        if key in extra:
            lines.append(row('data licence' if key == 'data_licence' else 'licence', extra[key]))
    ranges = extra.get('disparity_ranges', str(meta['max_disparity_px']))
    lines.append(row('trained ranges', f'{ranges.replace(",", ", ")} px (max disparity)'))
    if 'total_iterations' in extra:
        trained = f'{int(extra["total_iterations"]):,} steps'
        if 'total_samples' in extra:
            trained += f', {int(extra["total_samples"]):,} samples'
        recipe = _json_field(extra, 'full_refinement_recipe')
        if (refinement := _refinement_steps(str(meta['version']), recipe)) is not None:
            trained += f'; {refinement}'
        lines.append(row('training', trained))
    refined = _json_field(extra, 'full_refinement_validation')
    recipe = _json_field(extra, 'full_refinement_recipe')
    pairs = recipe.get('val_pairs')
    where = f'synthetic validation{f", {pairs} pairs" if pairs else ""}'
    donor = extra.get('full_refinement_from')
    if donor is not None:  # a refinement fitted on another network's output
        if (shown := _figures(extra)) is not None:
            where = extra.get('validation_set', 'validation').replace('=<dir>:1', '')
            lines.append(row('validation', f'{where}: {shown} (before the refinement)'))
        lines.append(row('refinement', f'from {donor} (trained on that network)'))
    elif (shown := _figures(refined)) is not None:
        # the refinement's own validation: each dataset source it was scored on, then the
        # synthetic pairs
        sources = [str(text).split('=', 1)[0] for text in recipe.get('val_data', [])]
        for name, prefix in [*((n, f'{n}_') for n in sources), (where, '')]:
            if (shown := _figures(refined, prefix=prefix)) is None:
                continue
            lines.append(row('validation', f'{name}: {shown}'))
            if (before := _figures(refined, '_network', prefix)) is not None:
                lines.append(row('', f'(before the refinement: {before})'))
    elif (shown := _figures(extra) or _figures(extra, '_att')) is not None:
        lines.append(row('validation', f'synthetic validation: {shown}'))
    if removed := extra.get(AGGREGATION_REMOVED_KEY):
        lines.append(row('aggregation', f'left out of {removed}: the validation figures above '
                                        'were measured with it'))
    if FUSION_METADATA_KEY in extra:
        fitted = _json_field(extra, 'sgbm_fusion_recipe')
        scenes = int(fitted.get('scenes', 0)) + int(fitted.get('photographic_scenes', 0))
        fitted_on = f' on {scenes} synthetic scenes' if scenes else ''
        if fitted.get('data'):
            fitted_on += (' and ' if scenes else ' on ') + ', '.join(map(str, fitted['data']))
        parts = 'far choice and near blend' if fitted.get('near_blend') else 'far choice'
        try:
            measures = len(SgbmFusion.from_json(extra[FUSION_METADATA_KEY]).features)
            parts += f' over {measures} measures'
        except ValueError:
            parts += ' (unreadable: these weights do not load)'
        lines.append(row('SGBM fusion', f'{parts} fitted{fitted_on}; off with '
                                        '--no-sgbm-fusion or sgbm_fusion:=false'))
    return lines


def run(args: argparse.Namespace) -> int:
    info = describe()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f'acv_core {info["version"]} (the raw metadata: acv-stereo info --json)')
    for variant, entry in info['variants'].items():
        print('\n'.join(summary_lines(variant, entry)))
    return 0
