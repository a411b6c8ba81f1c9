"""Per-insole-cell compliant ground contact, all cells in one numpy pass.

Each cell of the shared insole grid (:func:`framework.insole.insole_layout`)
is a point on the sole with its own Hunt-Crossley normal law (shoe layer in
series with the terrain, never pulling), its own bristle for friction (a
tangential spring anchored where the cell touched down, clipped at mu F_n, so
static friction is real and nothing creeps), and, on plastic terrain, its own
permanent set. The pressure map, F_z, M_y and CoP therefore come from the
physics. Forces are in world axes; the moment is about +y at the ankle axis.
"""

from __future__ import annotations

import math

import numpy as np

from framework.insole import InsoleLayout
from framework.signals import FloatArray
from hal.sim.terrain import ContactLaw, GroundProfile


class FootContact:
    """Contact state of one foot. Call :meth:`compute` once per plant step."""

    def __init__(self, layout: InsoleLayout, ankle_height_m: float, law: ContactLaw,
                 ground: GroundProfile, bristle_ratio: float, cell_mass_kg: float,
                 bristle_damping_ratio: float = 1.0, damping: bool = True) -> None:
        self.x = layout.x_m.astype(float).copy()
        self.n = layout.n_cells
        self.area = layout.cell_area_m2
        self.h = ankle_height_m
        self.law = law
        self.ground = ground
        self.damping = damping and law.damping_s_m > 0.0
        self.k_b = bristle_ratio * law.linear_stiffness * self.area
        self.c_b = 2.0 * bristle_damping_ratio * math.sqrt(self.k_b * cell_mass_kg)
        self.sin_a = math.sin(ground.slope_rad)
        self.cos_a = math.cos(ground.slope_rad)
        self.anchor_k = np.zeros(self.n)
        self.set_m = np.zeros(self.n)
        # Work buffers of the hot path (no allocation per step).
        self._px, self._pz, self._vx, self._vz = (np.zeros(self.n) for _ in range(4))
        self._depth, self._tmp, self._fn, self._kpt = (np.zeros(self.n) for _ in range(4))
        self._raw, self._limit, self._ft, self._zeros = (np.zeros(self.n) for _ in range(4))
        self._slip = np.zeros(self.n, dtype=bool)
        self.depth = np.zeros(self.n)
        self.pressure_pa = np.zeros(self.n)
        self.fn = np.zeros(self.n)
        self.ft = np.zeros(self.n)
        self.fx = 0.0
        self.fz = 0.0
        self.my = 0.0
        self.in_contact = False

    def reset_anchors(self, ax: float, az: float, pitch: float) -> None:
        """Anchor every bristle at the current cell positions (zero shear)."""
        c, s = math.cos(pitch), math.sin(pitch)
        px = ax + c * self.x - s * self.h  # R_y(pitch) applied to (x, -h)
        pz = az - s * self.x - c * self.h
        self.anchor_k[:] = self.k_b * (px * self.cos_a + pz * self.sin_a)

    def compute(self, ax: float, az: float, pitch: float, vax: float, vaz: float,
                omega: float) -> None:
        """Cell forces for the ankle at (ax, az) with foot ``pitch``, ankle
        velocity (vax, vaz) and foot pitch rate ``omega``.

        Written as scalar-folded ufuncs (about 30 passes over 101 cells): this
        is the plant's hot path."""
        c, s = math.cos(pitch), math.sin(pitch)
        h = self.h
        # Cell positions px = ax + c x - s h, pz = az - s x - c h; velocities from omega x r.
        px = np.multiply(self.x, c, out=self._px)
        px += ax - s * h
        pz = np.multiply(self.x, -s, out=self._pz)
        pz += az - c * h
        if self._airborne(float(pz[0]), float(pz[-1]), float(px[0]), float(px[-1])):
            self._clear(px)
            return
        vx = np.multiply(pz, omega, out=self._vx)
        vx += vax - omega * az
        vz = np.multiply(px, -omega, out=self._vz)
        vz += vaz + omega * ax
        sa, ca = self.sin_a, self.cos_a
        depth = np.subtract(self.ground.height(px), pz, out=self._depth)
        if sa != 0.0:
            depth *= ca
        law = self.law
        p = law.elastic_pressure(depth, self.set_m)
        if law.plastic:
            law.update_set(depth, p, self.set_m)
        if self.damping:
            # Hunt-Crossley factor (1 + c d_dot), d_dot along the normal, never pulling.
            rate = np.multiply(vz, -ca * law.damping_s_m, out=self._tmp)
            if sa != 0.0:
                rate += (sa * law.damping_s_m) * vx
            rate += 1.0
            np.maximum(rate, 0.0, out=rate)
            p *= rate
        fn = np.multiply(p, self.area, out=self._fn)
        # Bristle in tangent coordinates; ``a`` is k_b x anchor. A slipping (or
        # airborne, F_n = 0) cell drags its anchor so its spring sits at mu F_n.
        if sa != 0.0:
            pt = px * ca + pz * sa
            vt = vx * ca + vz * sa
        else:
            pt, vt = px, vx
        kpt = np.multiply(pt, self.k_b, out=self._kpt)
        raw = np.subtract(self.anchor_k, kpt, out=self._raw)
        raw -= self.c_b * vt
        limit = np.multiply(fn, law.friction, out=self._limit)
        ft = np.minimum(raw, limit, out=self._ft)
        np.negative(limit, out=limit)
        np.maximum(ft, limit, out=ft)
        slipping = np.not_equal(ft, raw, out=self._slip)
        np.add(kpt, ft, out=self._tmp)
        np.copyto(self.anchor_k, self._tmp, where=slipping)
        if sa != 0.0:
            fx_cells = ft * ca - fn * sa
            fz_cells = fn * ca + ft * sa
        else:
            fx_cells, fz_cells = ft, fn
        fx = float(fx_cells.sum())
        fz = float(fz_cells.sum())
        # Moment about the ankle: sum (rz fx - rx fz) with r = p - ankle.
        self.my = float(pz @ fx_cells) - az * fx - float(px @ fz_cells) + ax * fz
        self.fx, self.fz = fx, fz
        self.in_contact = fz > 0.0
        if law.plastic and not self.in_contact:
            self.set_m[:] = 0.0  # a new footprint on fresh ground
        self.depth = depth
        self.pressure_pa = p
        self.fn = fn
        self.ft = ft

    def _airborne(self, z_heel: float, z_toe: float, x_heel: float, x_toe: float) -> bool:
        """True when no cell can touch: the sole's ends clear the highest ground nearby."""
        top = max(self.ground.nominal_height(x_heel), self.ground.nominal_height(x_toe))
        return min(z_heel, z_toe) > top + self.ground.rough_max_m + 0.002

    def _clear(self, px: FloatArray) -> None:
        np.multiply(px, self.k_b * self.cos_a, out=self.anchor_k)
        if self.sin_a != 0.0:
            self.anchor_k += (self.k_b * self.sin_a) * self._pz
        self.fn = self._fn
        self.fn[:] = 0.0
        self.ft = self._ft
        self.ft[:] = 0.0
        self.pressure_pa = self._zeros
        self.depth = self._pz - self._pz - 1.0
        self.fx = self.fz = self.my = 0.0
        self.in_contact = False
        if self.law.plastic:
            self.set_m[:] = 0.0

    @property
    def max_depth_m(self) -> float:
        return float(self.depth.max())

    def sinkage_m(self) -> float:
        """Force-weighted mean penetration (shoe + terrain), 0 when unloaded."""
        total = float(self.fn.sum())
        return float(self.fn @ self.depth) / total if total > 0.0 else 0.0

    def cop_x_m(self) -> float:
        """Centre of pressure along the foot (foot frame, from the ankle), NaN unloaded."""
        total = float(self.fn.sum())
        return float(self.fn @ self.x) / total if total > 0.0 else float("nan")
