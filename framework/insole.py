"""Insole cell layout: one home for the grid every part uses (simulated
contact, insole processing, the dashboard's map, the insole sender).

A square grid of ``cell_pitch_m`` over a foot outline whose width follows a
heel / arch / ball / toe profile. With the Tactilus SP049 numbers of
REFERENCE_DATA.md section 4 (12.8 mm pitch, 26 cm, heel 6.4 cm, arch 5.5 cm,
ball 9.6 cm) it yields 101 cells of 1.64 cm^2; the real SP049 layout is
unpublished [verify], so the layout is generated, not copied.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from framework.config.device import InsoleGeometry
from framework.signals import FloatArray

#: Width profile knots: (fraction of length from the heel edge, which width).
_PROFILE: tuple[tuple[float, str], ...] = (
    (0.00, "heel_tip"), (0.12, "heel"), (0.30, "heel"), (0.45, "arch"),
    (0.55, "arch"), (0.70, "ball"), (0.82, "ball"), (1.00, "toe_tip"),
)


@dataclass(frozen=True)
class InsoleLayout:
    """Cell centres in the foot frame (origin under the ankle axis, x forward,
    y left), metres, and the cell area in m^2."""

    x_m: FloatArray
    y_m: FloatArray
    row: np.ndarray
    col: np.ndarray
    cell_area_m2: float
    pitch_m: float

    @property
    def n_cells(self) -> int:
        return int(self.x_m.shape[0])

    def outline(self, geometry: InsoleGeometry, samples: int = 40) -> FloatArray:
        """Closed outline polygon (x, y) for drawing."""
        s = np.linspace(0.0, 1.0, samples)
        half = 0.5 * np.array([_width(geometry, v) for v in s])
        x = geometry.heel_x_m + s * geometry.length_m
        top = np.stack([x, half], axis=1)
        bottom = np.stack([x[::-1], -half[::-1]], axis=1)
        return np.concatenate([top, bottom, top[:1]])


def _width(geometry: InsoleGeometry, s: float) -> float:
    values = {
        "heel_tip": 0.8 * geometry.heel_width_m,
        "heel": geometry.heel_width_m,
        "arch": geometry.arch_width_m,
        "ball": geometry.ball_width_m,
        "toe_tip": 0.65 * geometry.ball_width_m,
    }
    knots = np.array([k for k, _ in _PROFILE])
    widths = np.array([values[name] for _, name in _PROFILE])
    return float(np.interp(s, knots, widths))


@lru_cache(maxsize=16)
def insole_layout(geometry: InsoleGeometry) -> InsoleLayout:
    """Cells whose centre lies inside the outline. Raises if the count differs
    from ``geometry.expected_cells`` (a device file describing another insole
    must state its own count)."""
    pitch = geometry.cell_pitch_m
    rows = int(np.floor(geometry.length_m / pitch))
    xs, ys, rr, cc = [], [], [], []
    for r in range(rows):
        s = (r + 0.5) * pitch / geometry.length_m
        half = 0.5 * _width(geometry, s)
        max_col = int(np.floor(half / pitch * 2.0))
        # columns centred on y = 0 for odd counts, offset by half a pitch for even counts
        for n in range(max_col, 0, -1):
            if n * pitch <= 2.0 * half + 1e-12:
                break
        else:
            n = 0
        for c in range(n):
            xs.append(geometry.heel_x_m + (r + 0.5) * pitch)
            ys.append((c - (n - 1) / 2.0) * pitch)
            rr.append(r)
            cc.append(c)
    layout = InsoleLayout(np.array(xs), np.array(ys), np.array(rr), np.array(cc), pitch * pitch, pitch)
    if layout.n_cells != geometry.expected_cells:
        raise ValueError(f"insole geometry gives {layout.n_cells} cells, expected {geometry.expected_cells}")
    return layout
