"""Argument types shared by the command lines: sizes, number lists, disparity ranges and
confidence thresholds.
"""

from __future__ import annotations

import argparse
import itertools
import math
from collections.abc import Callable
from typing import TypeVar

__all__ = [
    'number_list',
    'parse_disparity_ranges',
    'parse_ranges',
    'parse_size',
    'parse_thresholds',
]

Number = TypeVar('Number', int, float)

# --------------------------------------------------------------------------------------
# Command line


def parse_size(text: str) -> tuple[int, int]:
    """``'HxW'`` -> (H, W), for command-line options."""
    h, sep, w = text.lower().partition('x')
    if not sep or not h.isdigit() or not w.isdigit():
        raise argparse.ArgumentTypeError(f'expected HxW, e.g. 256x512, got {text!r}')
    return int(h), int(w)


def number_list(text: str, kind: Callable[[str], Number]) -> tuple[Number, ...]:
    """``'1,2, 3'`` -> its comma-separated numbers converted by ``kind`` (``int`` or
    ``float``); () when any of them does not convert, for the option parsers to reject."""
    try:
        return tuple(kind(part) for part in text.split(','))
    except ValueError:
        return ()


def parse_ranges(text: str) -> tuple[float, ...]:
    """``'24,48,96'`` -> (24.0, 48.0, 96.0): increasing positive disparities (px)."""
    edges = number_list(text, float)
    if (not edges or any(not math.isfinite(e) or e <= 0 for e in edges)
            or any(b <= a for a, b in itertools.pairwise(edges))):
        raise argparse.ArgumentTypeError(
            f'expected increasing positive disparities in px, e.g. 24,48,96, got {text!r}')
    return edges


def parse_thresholds(text: str) -> tuple[float, ...]:
    """``'0.5,0.9'`` -> (0.5, 0.9): distinct confidence thresholds in [0, 1], sorted."""
    values = number_list(text, float)
    if not values or any(not 0.0 <= v <= 1.0 for v in values) or len(set(values)) < len(values):
        raise argparse.ArgumentTypeError(
            f'expected distinct confidence thresholds in [0, 1], e.g. 0.5,0.9, got {text!r}')
    return tuple(sorted(values))

def parse_disparity_ranges(text: str) -> tuple[int, ...]:
    """``'64,128,192'`` -> (64, 128, 192): distinct positive integers (px), for
    ``--disparity-ranges``; whether the network runs at each is checked with the config."""
    values = number_list(text, int)
    if not values or min(values) < 1 or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(
            f'expected distinct positive disparities in px, e.g. 64,128,192, got {text!r}')
    return tuple(sorted(values))
