"""What a probe-grid backend shows of its grid: `ProbeView`, the data ``gipipe preview --probes``
draws (`gipipe.cli.preview`).

A backend that lights the scene from irradiance probes declares

    def probe_view(self, scene, settings) -> ProbeView

(its bake's probe positions, validity and irradiance), and the preview finds it through the
registry; nothing outside the backend knows how it bakes. The irradiance is what the probe's
spheres show: E(n) = sum_k c_k Y_k(n) in `gipipe.scene.lights`' real SH basis and band order (its
``sh9``: Y_00, Y_1-1 ~ y, Y_10 ~ z, Y_11 ~ x, then band 2), already convolved with the clamped
cosine (Ramamoorthi & Hanrahan 2001), so a constant radiance L around the probe is E = pi L.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gipipe.errors import GipipeError
from gipipe.scene.lights import sh9

SH_COEFFICIENTS = 9


@dataclass(frozen=True, eq=False)
class ProbeView:
    """A probe grid as the preview draws it.

    positions: (n, 3) float64 world units; valid: (n,) bool, False for a probe inside geometry
    (its values were filled from its neighbours: the preview marks it instead of shading it);
    irradiance_sh: (n, 9, 3) float, per probe and colour channel the SH L2 coefficients of the
    irradiance E(n) [W / unit^2] (module doc), direct plus indirect light."""

    positions: np.ndarray
    valid: np.ndarray
    irradiance_sh: np.ndarray

    def __post_init__(self):
        positions = np.asarray(self.positions, np.float64)
        valid = np.asarray(self.valid)
        sh = np.asarray(self.irradiance_sh, np.float64)
        n = positions.shape[0] if positions.ndim == 2 else -1
        if positions.ndim != 2 or positions.shape[1] != 3:
            raise GipipeError(f"probes: positions must be (n, 3), got {positions.shape}")
        if valid.shape != (n,) or valid.dtype != bool:
            raise GipipeError(f"probes: valid must be ({n},) bool, got {valid.shape} "
                              f"{valid.dtype}")
        if sh.shape != (n, SH_COEFFICIENTS, 3):
            raise GipipeError(f"probes: irradiance_sh must be ({n}, {SH_COEFFICIENTS}, 3), got "
                              f"{sh.shape}")
        for name, values in (("positions", positions), ("irradiance_sh", sh)):
            if not np.all(np.isfinite(values)):
                raise GipipeError(f"probes: {name} has NaN/Inf values")
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "valid", valid)
        object.__setattr__(self, "irradiance_sh", sh)

    @property
    def count(self) -> int:
        return len(self.positions)

    def irradiance(self, normals: np.ndarray, which=slice(None)) -> np.ndarray:
        """E(n) (m, v, 3) of the probes ``which`` (an index or mask selecting m of them) at unit
        directions ``normals`` (v, 3)."""

        basis = sh9(np.asarray(normals, np.float64))                        # (v, 9)
        return np.einsum("vk,mkc->mvc", basis, self.irradiance_sh[which])
