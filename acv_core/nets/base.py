"""The interface both networks implement: :class:`StereoNetwork` builds the shared trunk and
the group-wise correlation and patch-matching volumes, and defines the eval-mode output."""

from __future__ import annotations

import operator
from typing import Any, Self

import torch
from torch import Tensor, nn
from torch.profiler import record_function

from acv_core.errors import InputError
from acv_core.nets.layers import (
    GROUP_DILATIONS,
    GROUP_SPLIT,
    NUM_GROUPS,
    FeatureTrunk,
    TrunkFeatures,
)
from acv_core.nets.volumes import adaptive_patch_matching, groupwise_correlation_volume, patch_conv

__all__ = [
    'StereoNetwork',
    'integer_disparity',
]


# --------------------------------------------------------------------------------------
# Common network interface


def integer_disparity(max_disparity_px: object) -> int:
    """A maximum disparity as a Python int (NumPy integers too); bools and floats refused."""
    if isinstance(max_disparity_px, bool):
        raise InputError(f'max_disparity_px: expected an int, got {max_disparity_px!r}')
    try:
        return operator.index(max_disparity_px)  # type: ignore[arg-type]
    except TypeError:
        raise InputError(f'max_disparity_px: expected an int, got {max_disparity_px!r}') from None


class StereoNetwork(nn.Module):
    """Base class of the assembled networks: shared attributes and input checks.

    Attributes:
        variant: the name in :data:`acv_core.nets.builder.VARIANTS`.
        max_disparity_px: default maximum disparity (a multiple of ``disparity_step``).
        stride: padded image sizes must be multiples of this.
        disparity_step: maximum disparities must be multiples of this.
        attention_only: train / evaluate only the attention branch (training stage 1).
        freeze_attention: run the trunk and the attention branch without gradients
            (training stage 2). They are then also kept in eval mode by :meth:`train`, so
            their BatchNorms use and keep their running statistics: the rest trains on the
            features it will see in inference, and d_att does not drift. (The official
            ACVNet training leaves them in train mode.) Set the flag before ``train()``.
        frozen_modules: the submodules ``freeze_attention`` covers.
        frozen_batchnorm: :meth:`train` keeps every BatchNorm in eval mode, so that it
            normalises with its running statistics and never updates them (fine-tuning
            trained weights with small batches). Set it before ``train()``.
    """

    variant: str = ''
    stride: int = 1
    disparity_step: int = 64
    batch_sides_in_eval: bool = False
    frozen_modules: tuple[str, ...] = ()
    #: The submodules :meth:`add_patch_matching` registers.
    patch_modules = ('patch', 'patch_l1', 'patch_l2', 'patch_l3')
    feature_extraction: FeatureTrunk
    patch: nn.Conv3d
    patch_l1: nn.Conv3d
    patch_l2: nn.Conv3d
    patch_l3: nn.Conv3d

    def __init__(
        self, *, max_disparity_px: int, attention_only: bool, freeze_attention: bool
    ) -> None:
        super().__init__()
        self.max_disparity_px = self.check_max_disparity(max_disparity_px)
        self.attention_only = attention_only
        self.freeze_attention = freeze_attention
        self.frozen_batchnorm = False

    def train(self, mode: bool = True) -> Self:
        """``nn.Module.train``; with ``freeze_attention`` the frozen part, and with
        ``frozen_batchnorm`` every BatchNorm, stays in eval mode."""
        super().train(mode)
        if mode and self.freeze_attention:
            for name in self.frozen_modules:
                getattr(self, name).eval()
        if mode and self.frozen_batchnorm:
            for module in self.modules():
                if isinstance(module, nn.BatchNorm2d | nn.BatchNorm3d):
                    module.eval()
        return self

    def check_max_disparity(self, max_disparity_px: int) -> int:
        step = self.disparity_step
        max_disparity_px = integer_disparity(max_disparity_px)
        if max_disparity_px < step or max_disparity_px % step:
            raise InputError(
                f'{self.variant}: max_disparity_px must be a positive multiple of {step}, got '
                f'{max_disparity_px} (acv_core.nets.builder.round_max_disparity gives the next '
                'one)'
            )
        return max_disparity_px

    def check_inputs(self, left: Tensor, right: Tensor, max_disparity_px: int | None) -> int:
        """Validate padded inputs; return the maximum disparity to run at."""
        if left.dim() != 4 or left.shape[1] != 3:
            raise InputError(f'left: expected shape (B, 3, H, W), got {tuple(left.shape)}')
        if right.shape != left.shape:
            raise InputError(
                f'right: expected the shape of left {tuple(left.shape)}, got {tuple(right.shape)}'
            )
        height, width = left.shape[-2:]
        if height % self.stride or width % self.stride or min(height, width) == 0:
            raise InputError(
                f'{self.variant}: H and W must be multiples of {self.stride}, got {height}x{width}'
                ' (acv_core.nets.builder.run_network pads any size)'
            )
        if self.training and self.attention_only and self.freeze_attention:
            raise InputError('attention_only and freeze_attention cannot both be set in training')
        if max_disparity_px is None:
            return self.max_disparity_px
        return self.check_max_disparity(max_disparity_px)

    def both_sides(self, module: nn.Module, left: Tensor, right: Tensor) -> tuple[Any, Any]:
        """``(module(left), module(right))``; one batched call in eval mode if allowed.

        ``module`` returns a tensor or a NamedTuple of tensors (split along the batch).
        """
        if self.training or not self.batch_sides_in_eval:
            return module(left), module(right)
        both = module(torch.cat((left, right), dim=0))
        batch = left.shape[0]
        if isinstance(both, Tensor):
            return both[:batch], both[batch:]
        return type(both)(*(t[:batch] for t in both)), type(both)(*(t[batch:] for t in both))

    def add_patch_matching(self) -> None:
        """Register the MAPM convs ``patch``, ``patch_l1``, ``patch_l2``, ``patch_l3``."""
        self.patch = patch_conv(NUM_GROUPS, 1)
        self.patch_l1 = patch_conv(GROUP_SPLIT[0], GROUP_DILATIONS[0])
        self.patch_l2 = patch_conv(GROUP_SPLIT[1], GROUP_DILATIONS[1])
        self.patch_l3 = patch_conv(GROUP_SPLIT[2], GROUP_DILATIONS[2])

    def match_features(
        self, left: Tensor, right: Tensor, num_disparities: int
    ) -> tuple[TrunkFeatures, TrunkFeatures, Tensor]:
        """Trunk on each image, group-wise correlation and MAPM.

        The trunk runs once per image, so that train-mode batch statistics are per image;
        with ``batch_sides_in_eval`` an eval-mode network runs both images as one batch
        (the same result, with better use of the convolution kernels).

        Returns:
            the left and right trunk features and the MAPM volume (B, 40, D, H/s, W/s).
        """
        with record_function('features'):
            features_left, features_right = self.both_sides(self.feature_extraction, left, right)
        with record_function('cost_volumes'):
            correlation = groupwise_correlation_volume(
                features_left.correlation, features_right.correlation, num_disparities, NUM_GROUPS
            )
            patch_volume = adaptive_patch_matching(
                correlation, self.patch, (self.patch_l1, self.patch_l2, self.patch_l3)
            )
        return features_left, features_right, patch_volume
