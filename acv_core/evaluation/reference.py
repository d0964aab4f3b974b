"""A TIMING REFERENCE, not a product network: the official Fast-ACVNet's architecture with
random weights, so that ``acv-stereo bench`` can time "the official Fast-ACVNet fp32 forward"
in the same process and run as this package's networks.

Written for this package from the published description of Fast-ACVNet (Xu et al.,
*Accurate and Efficient Stereo Matching via Attention Concatenation Volume*, TPAMI 2023;
the CVPR 2022 paper's real-time variant as released), not from its code: a MobileNetV2-100
feature trunk (1/2 to 1/32) with an upsampling path back to 1/4, 1/4-resolution stems of the
image, a normalised correlation volume at 1/4 over D/4 disparities regularised by a small
hourglass with image-feature attention into attention weights, the top-24 disparities of
that attention, a concatenation volume at those disparities weighted by the attention, an
hourglass with feature attention, top-2 regression and a learned 3x3 context upsampling to
full resolution. Its arithmetic and tensor sizes follow that description; its weights are
random (nothing is downloaded) and its output means nothing: only its latency is used.
Sizes: H and W multiples of 32, the maximum disparity a multiple of 16.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    'ReferenceFastACVNet',
    'reference_forward',
]

_SLOPE = 0.01
#: MobileNetV2-100's inverted residual stages: expansion, channels, blocks, stride.
_MOBILENET_V2 = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1),
                 (6, 160, 3, 2), (6, 320, 1, 1))
TOP_K = 24


def _basic(in_ch: int, out_ch: int, *, is_3d: bool = False, deconv: bool = False,
           bn: bool = True, relu: bool = True, kernel_size: int = 3, stride: int = 1,
           padding: int = 0) -> nn.Sequential:
    kind: type[nn.Module]
    if is_3d:
        kind = nn.ConvTranspose3d if deconv else nn.Conv3d
    else:
        kind = nn.ConvTranspose2d if deconv else nn.Conv2d
    conv = kind(in_ch, out_ch, kernel_size=kernel_size, stride=stride, padding=padding,
                bias=False)
    layers: list[nn.Module] = [conv]
    if bn:
        layers.append(nn.BatchNorm3d(out_ch) if is_3d else nn.BatchNorm2d(out_ch))
    if relu:
        layers.append(nn.LeakyReLU(_SLOPE))
    return nn.Sequential(*layers)


class _InvertedResidual(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, stride: int, expansion: int) -> None:
        super().__init__()
        hidden = in_ch * expansion
        layers: list[nn.Module] = []
        if expansion != 1:
            layers += [nn.Conv2d(in_ch, hidden, 1, bias=False), nn.BatchNorm2d(hidden),
                       nn.ReLU6()]
        layers += [nn.Conv2d(hidden, hidden, 3, stride, 1, groups=hidden, bias=False),
                   nn.BatchNorm2d(hidden), nn.ReLU6(),
                   nn.Conv2d(hidden, out_ch, 1, bias=False), nn.BatchNorm2d(out_ch)]
        self.body = nn.Sequential(*layers)
        self.skip = stride == 1 and in_ch == out_ch

    def forward(self, x: Tensor) -> Tensor:
        y: Tensor = self.body(x)
        return x + y if self.skip else y


class _MobileNetV2(nn.Module):
    """MobileNetV2-100 up to its 1/32 stage; returns the 1/2, 1/4, 1/8, 1/16 and 1/32
    features (16, 24, 32, 96 and 160 channels)."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 32, 3, 2, 1, bias=False), nn.BatchNorm2d(32),
                                  nn.ReLU6())
        stages = []
        in_ch = 32
        for expansion, channels, blocks, stride in _MOBILENET_V2[:6]:
            stage = []
            for index in range(blocks):
                stage.append(_InvertedResidual(in_ch, channels, stride if index == 0 else 1,
                                               expansion))
                in_ch = channels
            stages.append(nn.Sequential(*stage))
        self.stages = nn.ModuleList(stages)

    def forward(self, x: Tensor) -> list[Tensor]:
        x2 = self.stages[0](self.stem(x))
        x4 = self.stages[1](x2)
        x8 = self.stages[2](x4)
        x16 = self.stages[4](self.stages[3](x8))
        x32 = self.stages[5](x16)
        return [x2, x4, x8, x16, x32]


class _Up(nn.Module):
    """Transposed convolution x2, concatenated with the skip, one 3x3 convolution."""

    def __init__(self, in_ch: int, out_ch: int, *, is_3d: bool = False) -> None:
        super().__init__()
        self.up = _basic(in_ch, out_ch, deconv=True, is_3d=is_3d, kernel_size=4, stride=2,
                         padding=1)
        self.conv = _basic(2 * out_ch, 2 * out_ch, is_3d=is_3d, kernel_size=3, padding=1)

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        out: Tensor = self.conv(torch.cat((self.up(x), skip), dim=1))
        return out


class _FeatureAttention(nn.Module):
    def __init__(self, volume_ch: int, feature_ch: int) -> None:
        super().__init__()
        self.att = nn.Sequential(_basic(feature_ch, feature_ch // 2, kernel_size=1),
                                 nn.Conv2d(feature_ch // 2, volume_ch, 1))

    def forward(self, volume: Tensor, feature: Tensor) -> Tensor:
        return torch.sigmoid(self.att(feature)).unsqueeze(2) * volume


def _down3d(in_ch: int, out_ch: int) -> nn.Sequential:
    return nn.Sequential(_basic(in_ch, out_ch, is_3d=True, kernel_size=3, stride=2, padding=1),
                         _basic(out_ch, out_ch, is_3d=True, kernel_size=3, padding=1))


def _up3d(in_ch: int, out_ch: int, *, last: bool = False) -> nn.Sequential:
    return _basic(in_ch, out_ch, is_3d=True, deconv=True, bn=not last, relu=not last,
                  kernel_size=4, stride=2, padding=1)


def _agg(in_ch: int, out_ch: int) -> nn.Sequential:
    return nn.Sequential(_basic(in_ch, out_ch, is_3d=True, kernel_size=1),
                         _basic(out_ch, out_ch, is_3d=True, kernel_size=3, padding=1),
                         _basic(out_ch, out_ch, is_3d=True, kernel_size=3, padding=1))


class _AttentionHourglass(nn.Module):
    """Two levels (1/8, 1/16) with feature attention; one channel out at 1/4."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.conv1, self.conv2 = _down3d(ch, 2 * ch), _down3d(2 * ch, 4 * ch)
        self.conv2_up, self.conv1_up = _up3d(4 * ch, 2 * ch), _up3d(2 * ch, 1, last=True)
        self.agg0 = _agg(4 * ch, 2 * ch)
        self.att8 = _FeatureAttention(2 * ch, 64)
        self.att16 = _FeatureAttention(4 * ch, 192)
        self.att_up8 = _FeatureAttention(2 * ch, 64)

    def forward(self, x: Tensor, features: list[Tensor]) -> Tensor:
        c1 = self.att8(self.conv1(x), features[1])
        c2 = self.att16(self.conv2(c1), features[2])
        c1 = self.att_up8(self.agg0(torch.cat((self.conv2_up(c2), c1), dim=1)), features[1])
        out: Tensor = self.conv1_up(c1)
        return out


class _Hourglass(nn.Module):
    """Three levels (1/8, 1/16, 1/32) with feature attention; one channel out at 1/4."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.conv1, self.conv2, self.conv3 = (_down3d(ch, 2 * ch), _down3d(2 * ch, 4 * ch),
                                              _down3d(4 * ch, 6 * ch))
        self.conv3_up, self.conv2_up = _up3d(6 * ch, 4 * ch), _up3d(4 * ch, 2 * ch)
        self.conv1_up = _up3d(2 * ch, 1, last=True)
        self.agg0, self.agg1 = _agg(8 * ch, 4 * ch), _agg(4 * ch, 2 * ch)
        self.att8, self.att16 = _FeatureAttention(2 * ch, 64), _FeatureAttention(4 * ch, 192)
        self.att32 = _FeatureAttention(6 * ch, 160)
        self.att_up16 = _FeatureAttention(4 * ch, 192)
        self.att_up8 = _FeatureAttention(2 * ch, 64)

    def forward(self, x: Tensor, features: list[Tensor]) -> Tensor:
        c1 = self.att8(self.conv1(x), features[1])
        c2 = self.att16(self.conv2(c1), features[2])
        c3 = self.att32(self.conv3(c2), features[3])
        c2 = self.att_up16(self.agg0(torch.cat((self.conv3_up(c3), c2), dim=1)), features[2])
        c1 = self.att_up8(self.agg1(torch.cat((self.conv2_up(c2), c1), dim=1)), features[1])
        out: Tensor = self.conv1_up(c1)
        return out


def _norm_correlation(left: Tensor, right: Tensor, bins: int) -> Tensor:
    """(B, 1, bins, H, W): cosine similarity of left[x] and right[x - d], 0 for x < d."""
    left = F.normalize(left, dim=1)
    right = F.normalize(right, dim=1)
    width = left.shape[-1]
    planes = [(left * F.pad(right, (d, 0))[..., :width]).mean(1) for d in range(bins)]
    return torch.stack(planes, dim=1).unsqueeze(1)


def _gather_right(right: Tensor, disparities: Tensor) -> Tensor:
    """(B, C, K, H, W): right[..., x - d_k], zero where x - d_k < 0 (integer d_k)."""
    batch, channels, height, width = right.shape
    count = disparities.shape[1]
    xs = torch.arange(width, device=right.device).view(1, 1, 1, width)
    source = xs - disparities.long()  # (B, K, H, W)
    inside = (source >= 0).unsqueeze(1)
    index = source.clamp(min=0).unsqueeze(1).expand(batch, channels, count, height, width)
    values = torch.gather(right.unsqueeze(2).expand(-1, -1, count, -1, -1), 4, index)
    return values * inside


class ReferenceFastACVNet(nn.Module):
    """The timing reference (module docstring); ``forward(left, right) -> (B, H, W)``."""

    stride = 32

    def __init__(self, max_disparity_px: int = 192) -> None:
        super().__init__()
        self.max_disparity_px = max_disparity_px
        self.trunk = _MobileNetV2()
        self.up16 = _Up(160, 96)
        self.up8 = _Up(192, 32)
        self.up4 = _Up(64, 24)
        self.conv4 = _basic(48, 48, kernel_size=3, padding=1)
        self.stem_2 = nn.Sequential(_basic(3, 32, kernel_size=3, stride=2, padding=1),
                                    nn.Conv2d(32, 32, 3, 1, 1, bias=False),
                                    nn.BatchNorm2d(32), nn.ReLU())
        self.stem_4 = nn.Sequential(_basic(32, 48, kernel_size=3, stride=2, padding=1),
                                    nn.Conv2d(48, 48, 3, 1, 1, bias=False),
                                    nn.BatchNorm2d(48), nn.ReLU())
        self.spx = nn.ConvTranspose2d(64, 9, kernel_size=4, stride=2, padding=1)
        self.spx_2 = _Up(24, 32)
        self.spx_4 = nn.Sequential(_basic(96, 24, kernel_size=3, padding=1),
                                   nn.Conv2d(24, 24, 3, 1, 1, bias=False),
                                   nn.BatchNorm2d(24), nn.ReLU())
        self.conv = _basic(96, 96, kernel_size=3, padding=1)
        self.desc = nn.Conv2d(96, 96, 1)
        self.corr_stem = _basic(1, 8, is_3d=True, kernel_size=3, padding=1)
        self.corr_att4 = _FeatureAttention(8, 96)
        self.hourglass_att = _AttentionHourglass(8)
        self.concat_feature = nn.Sequential(_basic(96, 32, kernel_size=3, padding=1),
                                            nn.Conv2d(32, 16, 3, 1, 1, bias=False))
        self.concat_stem = _basic(32, 16, is_3d=True, kernel_size=3, padding=1)
        self.concat_att4 = _FeatureAttention(16, 96)
        self.hourglass = _Hourglass(16)

    def _features(self, x: Tensor) -> tuple[list[Tensor], Tensor]:
        _x2, x4, x8, x16, x32 = self.trunk(x)
        f16 = self.up16(x32, x16)
        f8 = self.up8(f16, x8)
        f4 = self.conv4(self.up4(f8, x4))
        stem2 = self.stem_2(x)
        f4 = torch.cat((f4, self.stem_4(stem2)), dim=1)
        return [f4, f8, f16, x32], stem2

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        batch = left.shape[0]
        both, stem2 = self._features(torch.cat((left, right), dim=0))
        features = [f[:batch] for f in both]
        features_right = [f[batch:] for f in both]
        match = self.desc(self.conv(torch.cat((features[0], features_right[0]), dim=0)))
        bins = self.max_disparity_px // 4
        corr = _norm_correlation(match[:batch], match[batch:], bins)
        att = self.hourglass_att(self.corr_att4(self.corr_stem(corr), features[0]), features)
        att_prob = torch.softmax(att, dim=2)  # (B, 1, D/4, H/4, W/4)
        order = att_prob.argsort(dim=2, descending=True)[:, :, :TOP_K].sort(dim=2)[0]
        att_top = torch.gather(att_prob, 2, order)
        disparities = order.squeeze(1).float()  # (B, K, H/4, W/4)
        concat = self.concat_feature(torch.cat((features[0], features_right[0]), dim=0))
        volume = torch.cat((concat[:batch].unsqueeze(2).expand(-1, -1, TOP_K, -1, -1),
                            _gather_right(concat[batch:], disparities)), dim=1)
        volume = self.concat_att4(self.concat_stem(att_top * volume), features[0])
        cost = self.hourglass(volume, features).squeeze(1)  # (B, K, H/4, W/4)
        top2, where = cost.topk(2, dim=1)
        pred = (torch.softmax(top2, dim=1) * torch.gather(disparities, 1, where)).sum(1,
                                                                                     keepdim=True)
        spx = self.spx(self.spx_2(self.spx_4(features[0]), stem2[:batch]))
        return _context_upsample(pred * 4.0, torch.softmax(spx, dim=1))


def _context_upsample(disparity: Tensor, weights: Tensor) -> Tensor:
    """(B, 1, h, w) disparity to (B, H, W) by a learned 3x3 combination per output pixel."""
    batch, _, height, width = disparity.shape
    patches = F.unfold(disparity, 3, padding=1).view(batch, 9, height, width)
    patches = F.interpolate(patches, scale_factor=4, mode='nearest')
    return (patches * weights).sum(1)


def reference_forward(network: nn.Module, left: Tensor, right: Tensor) -> Tensor:
    """One eval-mode forward of the reference (or its rewritten copy) under inference mode
    (images padded by the caller to multiples of 32)."""
    with torch.inference_mode():
        out: Tensor = network(left, right)
    return out
