"""Terrain presets (``configs/terrains/*.yaml``) and the per-cell contact law
they define.

A terrain is data: stiffness ``k`` and exponent ``n`` of its Hunt-Crossley law
(p = k d^n (1 + c d_dot), pascal), friction, roughness and slope, optional
plastic set (grass, sand). The shoe layer sits in series with it. Numbers and
sources: shared REFERENCE_DATA.md section 3; ``docs/decisions/sim.md``.
A user adds a terrain by writing one YAML file; names resolve through
:func:`framework.config.find_data_file` (``terrains/<name>.yaml``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy._core.multiarray as np_multiarray
import numpy._core.umath as np_umath
from pydantic import Field, model_validator

from framework.config.base import StrictModel
from framework.config.loader import load_data_file
from framework.signals import FloatArray

# The compiled kernels behind ``np.interp`` and ``np.clip``: the public wrappers
# re-check dtypes on every call, which costs more than the work on 101 cells.
interp: Callable[..., FloatArray] = np_multiarray.interp
clip: np.ufunc = np_umath.clip  # type: ignore[attr-defined]  # present, not in the stubs

#: Extent and resolution of the tabulated ground profile (metres along x).
PROFILE_START_M = -10.0
PROFILE_END_M = 150.0
PROFILE_STEP_M = 0.002


class TerrainSpec(StrictModel):
    name: str
    description: str = ""
    stiffness: float = Field(gt=0.0, description="k of p = k d^n, N/m^(2+n)")
    exponent: float = Field(1.0, ge=1.0, le=2.0, description="n")
    damping_s_m: float = Field(0.7, ge=0.0, le=10.0, description="Hunt-Crossley c")
    friction: float = Field(0.8, gt=0.0, le=2.0, description="mu (static = kinetic, bristle model)")
    bristle_ratio: float = Field(0.5, gt=0.0, le=2.0,
                                 description="tangential / normal stiffness of the per-cell bristle")
    roughness_rms_m: float = Field(0.0, ge=0.0, le=0.05)
    roughness_wavelength_m: tuple[float, float] = Field((0.05, 0.5), description="(shortest, longest)")
    slope_deg: float = Field(0.0, ge=-20.0, le=20.0, description="uphill positive along +x")
    shoe_stiffness: float = Field(1.0e8, gt=0.0, description="shoe layer, N/m^3 (n = 1) [verify]")
    unloading_ratio: float | None = Field(
        None, ge=1.0, le=200.0,
        description="plastic terrain: unloading / loading stiffness (None = elastic)")
    sources: str = ""

    @model_validator(mode="after")
    def _wavelengths_ordered(self) -> TerrainSpec:
        lo, hi = self.roughness_wavelength_m
        if not 0.0 < lo < hi:
            raise ValueError("roughness_wavelength_m must be (shortest, longest) with 0 < shortest < longest")
        return self


def load_terrain(name: str, base_dir: Path | str) -> TerrainSpec:
    """Preset name (``rubber_floor``) or YAML path, resolved from ``base_dir``.
    Raises :class:`framework.config.ConfigError` naming what was looked for."""
    return load_data_file("terrains", name, TerrainSpec, Path(base_dir), path="sim.terrain")


def series_table(k_shoe: float, k_terrain: float, n: float,
                 samples: int = 400) -> tuple[FloatArray, FloatArray]:
    """(total penetration, pressure) of a linear shoe in series with k d^n.

    Inverting d(p) = p / k_shoe + (p / k_terrain)^(1/n) once and interpolating
    per step is exact to the table's resolution and costs one ``np.interp``.
    """
    p = np.concatenate([[0.0], np.logspace(-1.0, 7.5, samples)])
    d = p / k_shoe + (p / k_terrain) ** (1.0 / n)
    return d, p


@dataclass(frozen=True)
class ContactLaw:
    """Normal law of one terrain with the shoe: tables, damping, plastic set."""

    load_d: FloatArray
    load_p: FloatArray
    unload_d: FloatArray | None
    unload_p: FloatArray | None
    set_fraction: float
    shoe_stiffness: float
    damping_s_m: float
    friction: float
    linear_stiffness: float

    @classmethod
    def from_spec(cls, spec: TerrainSpec) -> ContactLaw:
        load_d, load_p = series_table(spec.shoe_stiffness, spec.stiffness, spec.exponent)
        unload_d = unload_p = None
        set_fraction = 0.0
        if spec.unloading_ratio is not None and spec.unloading_ratio > 1.0:
            unload_d, unload_p = series_table(spec.shoe_stiffness, spec.stiffness * spec.unloading_ratio,
                                              spec.exponent)
            # On the loading curve the permanent part of the terrain deflection is
            # delta (1 - R^(-1/n)); unloading then follows the R-times stiffer law.
            set_fraction = 1.0 - spec.unloading_ratio ** (-1.0 / spec.exponent)
        # Secant stiffness at 100 kPa: the scale for bristle stiffness and stability checks.
        d_ref = float(np.interp(1.0e5, load_p, load_d))
        return cls(load_d, load_p, unload_d, unload_p, set_fraction, spec.shoe_stiffness,
                   spec.damping_s_m, spec.friction, 1.0e5 / d_ref)

    @property
    def plastic(self) -> bool:
        return self.unload_d is not None

    def elastic_pressure(self, depth_m: FloatArray, set_m: FloatArray) -> FloatArray:
        """Pressure (Pa) before damping for penetration below the original surface."""
        p = interp(depth_m, self.load_d, self.load_p)
        if self.unload_d is not None and self.unload_p is not None:
            # min() picks the unloading branch below the previous maximum depth.
            np.minimum(p, interp(depth_m - set_m, self.unload_d, self.unload_p), out=p)
        return p

    def update_set(self, depth_m: FloatArray, pressure_pa: FloatArray, set_m: FloatArray) -> None:
        """Grow the permanent set in place from the terrain's share of the deflection."""
        terrain_deflection = np.divide(pressure_pa, self.shoe_stiffness)
        np.subtract(depth_m, terrain_deflection, out=terrain_deflection)
        terrain_deflection *= self.set_fraction
        np.maximum(set_m, terrain_deflection, out=set_m)

    def static_depth(self, pressure_pa: float) -> float:
        """Penetration (m) under a steady uniform pressure (on the loading branch)."""
        return float(np.interp(pressure_pa, self.load_p, self.load_d))


class GroundProfile:
    """Surface height z(x): a plane of the terrain's slope plus seeded,
    band-limited roughness tabulated at 2 mm (one ``np.interp`` per step)."""

    def __init__(self, spec: TerrainSpec, rng: np.random.Generator) -> None:
        self.slope_rad = float(np.deg2rad(spec.slope_deg))
        self.tan_slope = float(np.tan(self.slope_rad))
        self.x = np.arange(PROFILE_START_M, PROFILE_END_M, PROFILE_STEP_M)
        self.rough = _band_limited(rng, self.x.size, PROFILE_STEP_M, spec.roughness_wavelength_m,
                                   spec.roughness_rms_m)
        self.rough_max_m = float(np.abs(self.rough).max()) if self.rough.size else 0.0

    def height(self, x_m: FloatArray) -> FloatArray:
        z = interp(x_m, self.x, self.rough)
        if self.tan_slope != 0.0:
            z += self.tan_slope * x_m
        return z

    def nominal_height(self, x_m: float) -> float:
        """The plane without roughness (what a walking human plans on)."""
        return self.tan_slope * x_m


def _band_limited(rng: np.random.Generator, n: int, step: float, wavelengths: tuple[float, float],
                  rms: float) -> FloatArray:
    if rms <= 0.0:
        return np.zeros(n)
    spectrum = np.fft.rfft(rng.standard_normal(n))
    freq = np.fft.rfftfreq(n, d=step)
    lo, hi = 1.0 / wavelengths[1], 1.0 / wavelengths[0]
    spectrum[(freq < lo) | (freq > hi)] = 0.0
    profile = np.fft.irfft(spectrum, n)
    std = float(profile.std())
    return np.asarray(profile * (rms / std)) if std > 0.0 else np.zeros(n)
