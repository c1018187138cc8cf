"""Terrain of a synthetic city: gentle hills as a sum of long-wavelength sinusoids.

The same height function gives the z of map polylines, of ego poses, of LiDAR returns and
of the ground-height raster, so the four agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from m3tr.geometry import NDArrayFloat


@dataclass(frozen=True)
class GroundModel:
    """Height ``z = base_m + sum_k amp_k sin(w_k . xy + phase_k)`` in the city frame.

    Attributes:
        base_m: mean height.
        amplitude_m: (K,) amplitudes.
        wavevector: (K, 2) angular wave vectors in rad/m.
        phase_rad: (K,) phases.
    """

    base_m: float
    amplitude_m: NDArrayFloat
    wavevector: NDArrayFloat
    phase_rad: NDArrayFloat

    @classmethod
    def random(cls, rng: np.random.Generator, max_slope: float, num_waves: int = 3) -> GroundModel:
        """Draw hills whose steepest slope is at most ``max_slope``."""
        wavelength = rng.uniform(400.0, 1200.0, num_waves)
        heading = rng.uniform(0.0, np.pi, num_waves)
        k = 2 * np.pi / wavelength
        wavevector = np.stack([k * np.cos(heading), k * np.sin(heading)], axis=1)
        weights = rng.uniform(0.5, 1.0, num_waves)
        # slope <= sum amp_k * |w_k|; share the slope budget between the waves
        amplitude = max_slope * weights / weights.sum() / k
        return cls(
            base_m=float(rng.uniform(10.0, 60.0)),
            amplitude_m=amplitude,
            wavevector=wavevector,
            phase_rad=rng.uniform(0.0, 2 * np.pi, num_waves),
        )

    def height(self, xy: NDArrayFloat) -> NDArrayFloat:
        """Ground height (m) at (..., 2) city points; returns shape (...)."""
        xy = np.asarray(xy, dtype=np.float64)
        arg = xy @ self.wavevector.T + self.phase_rad
        return self.base_m + np.sin(arg) @ self.amplitude_m

    def gradient(self, xy: NDArrayFloat) -> NDArrayFloat:
        """Height gradient (dz/dx, dz/dy) at (..., 2) city points; returns shape (..., 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        arg = xy @ self.wavevector.T + self.phase_rad
        return (np.cos(arg) * self.amplitude_m) @ self.wavevector

    def lift(self, xy: NDArrayFloat) -> NDArrayFloat:
        """(N, 2) points -> (N, 3) points on the ground."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.concatenate([xy, self.height(xy)[..., None]], axis=-1)
