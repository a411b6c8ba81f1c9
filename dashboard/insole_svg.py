"""The insole pressure map as a small SVG: cells on the foot outline, the
CoP and its path over the current stance. Seen from above, toes up."""

from __future__ import annotations

import numpy as np

from framework.config.device import InsoleGeometry
from framework.insole import InsoleLayout

PX_PER_M = 700.0
MARGIN_PX = 12.0
#: Colour ramp knots (fraction of full scale -> RGB), dark blue to yellow.
_RAMP = np.array([[0.0, 235, 238, 245], [0.02, 40, 60, 150], [0.35, 30, 150, 140],
                  [0.7, 120, 200, 60], [1.0, 250, 230, 30]])


def pressure_colors(cells_kpa: np.ndarray, full_scale_kpa: float) -> list[str]:
    frac = np.clip(np.nan_to_num(cells_kpa, nan=0.0) / full_scale_kpa, 0.0, 1.0)
    rgb = np.stack([np.interp(frac, _RAMP[:, 0], _RAMP[:, k]) for k in (1, 2, 3)], axis=1)
    return ["#" + "".join(f"{int(c):02x}" for c in row) for row in rgb]


class InsoleMap:
    """Renders the map; the outline and cell positions are computed once."""

    def __init__(self, layout: InsoleLayout, geometry: InsoleGeometry) -> None:
        self.layout = layout
        self.geometry = geometry
        outline = layout.outline(geometry)
        self._x0 = float(outline[:, 0].max())
        self._y0 = float(outline[:, 1].max())
        self.width = (outline[:, 1].max() - outline[:, 1].min()) * PX_PER_M + 2 * MARGIN_PX
        self.height = (outline[:, 0].max() - outline[:, 0].min()) * PX_PER_M + 2 * MARGIN_PX
        pts = " ".join(f"{u:.1f},{v:.1f}" for u, v in (self._px(x, y) for x, y in outline))
        self._outline = f'<polygon points="{pts}" fill="none" stroke="#444" stroke-width="1.5"/>'
        half = 0.5 * layout.pitch_m * PX_PER_M - 0.4
        self._cells = [(u - half, v - half, 2 * half)
                       for u, v in (self._px(x, y) for x, y in zip(layout.x_m, layout.y_m, strict=True))]

    def _px(self, x_m: float, y_m: float) -> tuple[float, float]:
        # toes up, subject's left on the left when seen from above
        return ((self._y0 - y_m) * PX_PER_M + MARGIN_PX, (self._x0 - x_m) * PX_PER_M + MARGIN_PX)

    def svg(self, cells_kpa: np.ndarray, cop_m: np.ndarray | None, path_m: np.ndarray) -> str:
        colors = pressure_colors(cells_kpa, self.geometry.full_scale_kpa)
        parts = [f'<svg id="insole" xmlns="http://www.w3.org/2000/svg" width="{self.width:.0f}" '
                 f'height="{self.height:.0f}" viewBox="0 0 {self.width:.0f} {self.height:.0f}">',
                 self._outline]
        parts += [f'<rect class="cell" x="{u:.1f}" y="{v:.1f}" width="{s:.1f}" height="{s:.1f}" '
                  f'fill="{c}"/>' for (u, v, s), c in zip(self._cells, colors, strict=True)]
        if path_m.shape[0] >= 2:
            pts = " ".join(f"{u:.1f},{v:.1f}" for u, v in (self._px(x, y) for x, y in path_m))
            parts.append(f'<polyline id="cop-path" points="{pts}" fill="none" stroke="#d22" '
                         'stroke-width="1.5"/>')
        if cop_m is not None and np.all(np.isfinite(cop_m)):
            u, v = self._px(float(cop_m[0]), float(cop_m[1]))
            parts.append(f'<circle id="cop" cx="{u:.1f}" cy="{v:.1f}" r="4" fill="#d22" '
                         'stroke="white" stroke-width="1.5"/>')
        parts.append("</svg>")
        return "".join(parts)
