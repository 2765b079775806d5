"""Initial placement of particles without overlap.

`loose_lattice` puts particles on a simple cubic lattice of spacing
`2 a_max (1 + gap)` that fills a box layer by layer from the bottom, with a
random horizontal jitter that keeps every pair apart: a reproducible (from a
seed) loose start that gravity then settles.
"""

from __future__ import annotations

import math

import numpy as np

from jdem.errors import ConfigError


def loose_lattice(
    radius_m: np.ndarray,
    lower_m: tuple[float, float, float],
    upper_m: tuple[float, float, float],
    seed: int,
    gap: float = 0.05,
) -> np.ndarray:
    """Positions (N, 3) (m) of N spheres of radii `radius_m` in the box [lower, upper].

    Layers fill the x–y extent first, then stack upwards. Raises `ConfigError`
    if the box cannot hold N lattice sites.
    """
    count = radius_m.shape[0]
    spacing = 2.0 * float(np.max(radius_m)) * (1.0 + gap)
    lower, upper = np.asarray(lower_m, float), np.asarray(upper_m, float)
    sites = np.floor((upper - lower) / spacing).astype(int)
    capacity = int(np.prod(sites))
    if sites[0] * sites[1] == 0:
        allowed = f">= one lattice spacing 2 a_max (1 + gap) = {spacing:.4g} m along x and y"
        raise ConfigError("box.size_m", [float(size) for size in upper - lower], allowed)
    if count > capacity:
        needed_height = math.ceil(count / (sites[0] * sites[1])) * spacing
        raise ConfigError(
            "particle count",
            count,
            f"<= {capacity} lattice sites in the box (a height of at least {needed_height:.4g} m is needed)",
        )
    index = np.arange(count)
    layer_size = sites[0] * sites[1]
    grid = np.stack([index % sites[0], (index // sites[0]) % sites[1], index // layer_size], axis=-1)
    position = lower + (grid + 0.5) * spacing
    rng = np.random.default_rng(seed)
    slack = 0.5 * spacing - radius_m  # each sphere may move this far without reaching its cell's face
    jitter = rng.uniform(-1.0, 1.0, (count, 2)) * slack[:, None]
    position[:, :2] += jitter
    return position
