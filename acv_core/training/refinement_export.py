"""The weights ``acv-stereo train-refinement`` writes: the network's with the trained module
(:mod:`acv_core.training.refinement`, module docstring, 4).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

from acv_core.errors import InputError
from acv_core.nets.refinement import FullResolutionRefinement
from acv_core.training.refinement import RefinementConfig, source_weights

__all__ = [
    'export_weights',
]


def export_weights(cfg: RefinementConfig, head: FullResolutionRefinement, out: Path,
                   figures: dict[str, Any]) -> str:
    """Write the network's weights plus the module's (module docstring, 4); its version."""
    from acv_core.inference.fusion import METADATA_KEY as FUSION_METADATA_KEY
    from acv_core.inference.weights import (
        AGGREGATION_REMOVED_KEY,
        FULL_REFINEMENT_PREFIX,
        WeightsMetadata,
        has_half_aggregation,
        load_weights,
        refinement_steps_of,
        save_weights,
        strip_half_aggregation,
        with_refinement_steps,
        without_full_refinement,
    )

    source = source_weights(cfg.weights)
    state, meta = load_weights(source, variant='acvnet_fast')
    if meta is None:
        raise InputError(f'{source}: has no metadata (not written by acv-stereo train)')
    state = without_full_refinement(state)
    if not cfg.half_aggregation:
        state, meta = strip_half_aggregation(state, meta)
    extra = dict(meta.extra)
    trained_with_aggregation = has_half_aggregation(state)
    if not trained_with_aggregation:
        # the module was trained and scored on the network without it (--without-half-
        # aggregation, or weights that already lack it), so the caveat that the figures were
        # measured with the aggregation no longer holds; the version keeps its mark
        extra.pop(AGGREGATION_REMOVED_KEY, None)
    for key, value in head.state_dict().items():
        state[FULL_REFINEMENT_PREFIX + key] = value
    recipe: dict[str, Any] = {k: v for k, v in asdict(cfg).items()
                              if k not in ('run_dir', 'weights', 'data', 'val_data')}
    recipe['half_aggregation'] = trained_with_aggregation  # what the network had, not the flag
    sources = cfg.sources()
    for key, training in (('data', True), ('val_data', False)):
        if any(t == training for _, t in sources):
            recipe[key] = [spec.portable_text() for spec, t in sources if t == training]
    # a fusion was fitted on the output of the refinement replaced here: it does not carry over
    extra.pop(FUSION_METADATA_KEY, None)
    extra.pop('sgbm_fusion_recipe', None)
    # the refinement is now this network's own (trained on its output), not another's
    extra.pop('full_refinement_from', None)
    base_version, before = refinement_steps_of(meta.version)
    # A refinement replaced starts the count again; one continued (--init-refinement) adds to
    # it, and the recipe it started from is kept beside the new one.
    steps = cfg.steps
    if cfg.init_refinement:
        steps += before or 0
        recipe['init_refinement'] = meta.version
        if 'full_refinement_recipe' in meta.extra:
            extra['full_refinement_init_recipe'] = meta.extra['full_refinement_recipe']
    else:
        extra.pop('full_refinement_init_recipe', None)
    extra['full_refinement_recipe'] = json.dumps(recipe, sort_keys=True)
    extra['full_refinement_validation'] = json.dumps(
        {k: round(float(v), 4) for k, v in figures.items() if k.startswith('val_')},
        sort_keys=True)
    version = with_refinement_steps(base_version, steps)
    training_data = meta.training_data
    trained_on = [spec for spec, t in sources if t]
    if trained_on:
        from acv_core.datasets.sources import LICENCES

        names = ', '.join(spec.name for spec in trained_on)
        also = ' and synthetic scenes' if cfg.synthetic_weight > 0 else ''
        licences = [lic for lic in extra.get('data_licence', LICENCES['synthetic']).split('; ')
                    if lic]
        for spec in trained_on:
            if LICENCES[spec.family()] not in licences:
                licences.append(LICENCES[spec.family()])
        extra['data_licence'] = '; '.join(licences)
        network_data = training_data.partition('. Data licences: ')[0]
        clause = f'full-resolution refinement trained on {names}{also}'
        if clause not in network_data.split('; '):  # a continuation says it once
            network_data = f'{network_data}; {clause}'
        training_data = f'{network_data}. Data licences: {extra["data_licence"]}'
    save_weights(out, state, WeightsMetadata(variant=meta.variant,
                                             max_disparity_px=meta.max_disparity_px,
                                             training_data=training_data,
                                             version=version, extra=extra))
    return version
