"""A tiny RGB canvas for bird's-eye-view drawings (numpy only): points, lines, polygons, discs,
in metres of a square BEV window mapped to pixels (x forward = up, y left = left)."""
from __future__ import annotations

import numpy as np

__all__ = ["Canvas"]


class Canvas:
    """An (size, size, 3) uint8 image of the square ``[-extent, extent]^2`` m around the ego.

    The ego frame's x axis (forward) points up and y (left) points left, as BEV plots of
    nuScenes do. Colours are (r, g, b) in 0..255.
    """

    def __init__(self, size: int = 800, extent: float = 51.2, background=(18, 18, 24)) -> None:
        if size < 8 or extent <= 0:
            raise ValueError(f"need size >= 8 and extent > 0, got {size}, {extent}")
        self.size, self.extent = int(size), float(extent)
        self.image = np.empty((self.size, self.size, 3), np.uint8)
        self.image[:] = background

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) metres -> (..., 2) float pixel (column, row)."""
        xy = np.asarray(xy, np.float64)
        scale = self.size / (2 * self.extent)
        return np.stack([(self.extent - xy[..., 1]) * scale, (self.extent - xy[..., 0]) * scale], axis=-1)

    def _plot(self, cols: np.ndarray, rows: np.ndarray, colour, radius: int = 0) -> None:
        cols, rows = np.round(cols).astype(np.int64), np.round(rows).astype(np.int64)
        for dr in range(-radius, radius + 1):
            for dc in range(-radius, radius + 1):
                r, c = rows + dr, cols + dc
                keep = (r >= 0) & (r < self.size) & (c >= 0) & (c < self.size)
                self.image[r[keep], c[keep]] = colour

    def points(self, xy: np.ndarray, colour, radius: int = 0) -> None:
        """Dots at (N, 2) metres."""
        if len(xy):
            px = self.to_pixels(xy)
            self._plot(px[:, 0], px[:, 1], colour, radius)

    def line(self, a, b, colour, width: int = 1) -> None:
        """A segment from metres `a` to `b`, `width` pixels thick (odd widths are centred)."""
        pa, pb = self.to_pixels(np.asarray([a, b]))
        count = int(np.ceil(np.abs(pb - pa).max())) + 1
        t = np.linspace(0.0, 1.0, count)
        px = pa[None] + t[:, None] * (pb - pa)[None]
        self._plot(px[:, 0], px[:, 1], colour, max(width // 2, 0))

    def polyline(self, xy: np.ndarray, colour, width: int = 1, closed: bool = False) -> None:
        """Connected segments through (N, 2) metres (and back to the first with `closed`)."""
        xy = np.asarray(xy)
        for i in range(len(xy) - 1):
            self.line(xy[i], xy[i + 1], colour, width)
        if closed and len(xy) > 2:
            self.line(xy[-1], xy[0], colour, width)

    def box(self, x: float, y: float, w: float, l: float, yaw: float, colour, width: int = 1,
            heading: bool = True) -> None:
        """The outline of a box (centre x, y, width w, length l along yaw), with a heading tick."""
        c, s = np.cos(yaw), np.sin(yaw)
        corners = np.array([[l / 2, w / 2], [l / 2, -w / 2], [-l / 2, -w / 2], [-l / 2, w / 2]])
        world = corners @ np.array([[c, s], [-s, c]]) + np.array([x, y])
        self.polyline(world, colour, width, closed=True)
        if heading:
            self.line((x, y), (x + c * l / 2, y + s * l / 2), colour, width)

    def disc(self, xy, radius_m: float, colour) -> None:
        """A filled disc of `radius_m` metres."""
        cx, cy = self.to_pixels(np.asarray(xy))
        r = max(radius_m * self.size / (2 * self.extent), 1.0)
        rows, cols = np.ogrid[:self.size, :self.size]
        self.image[(rows - cy) ** 2 + (cols - cx) ** 2 <= r * r] = colour
