"""Figure parts for reports, drawn with Pillow: panels with ticks and a grid, lines, bands, points,
heatmaps, colour bars and legends.

``metrics.plot_curves`` draws one run's curves; the figures of several runs and of the analysis
(``minihil.plot``, ``minihil.analysis``) are made of the parts here, which reuse its font, ticks
and text wrapping (``metrics.font``, ``metrics.nice_ticks``)::

    fig = Figure(1200, 400, title="...", note="what the figure measures")
    p = fig.panel((0, 0, 0.5, 1), xlim=(0, 6000), ylim=(0, 1), xlabel="online env steps", ylabel="success rate")
    p.band(xs, lo, hi, COLORS[0]); p.line(xs, mean, COLORS[0])
    fig.legend([("HIL-SERL", COLORS[0])]); fig.save("out.png")

Coordinates of ``panel`` are fractions of the plotting area (left, top, right, bottom).
"""
import math

import numpy as np

from minihil.metrics import _tick_text, _wrap, font, nice_ticks

# Distinguishable colours (Okabe-Ito's palette, safe for colour-blind readers), as RGB.
COLORS = [(0, 114, 178), (213, 94, 0), (0, 158, 115), (204, 121, 167), (230, 159, 0), (86, 180, 233),
          (120, 120, 120)]
# Anchors of a perceptually ordered colour map (dark blue -> green -> yellow, as viridis).
_MAP = np.array([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], np.float64)


def colormap(values) -> np.ndarray:
    """Values in [0, 1] (any shape) -> RGB uint8 (..., 3), interpolating ``_MAP``."""
    v = np.clip(np.nan_to_num(np.asarray(values, np.float64)), 0.0, 1.0) * (len(_MAP) - 1)
    i = np.minimum(v.astype(int), len(_MAP) - 2)
    t = (v - i)[..., None]
    return np.rint(_MAP[i] * (1 - t) + _MAP[i + 1] * t).astype(np.uint8)


class Figure:
    """A white canvas with a title line on top and a wrapped note below the plotting area."""

    def __init__(self, width: int, height: int, title: str = "", note: str = ""):
        from PIL import Image, ImageDraw
        self.f_title, self.f_label, self.f_tick = font(18), font(15), font(13)
        measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
        self.notes = _wrap(note, lambda t: measure.textlength(t, font=self.f_tick), width - 24) if note else []
        self.titles = _wrap(title, lambda t: measure.textlength(t, font=self.f_title), width - 24) if title else []
        self.top = 8 + 24 * len(self.titles) + 24   # (the last 24 px: the legend's row)
        self.area = (0, self.top, width, self.top + height)   # the plotting area, in pixels
        self.img = Image.new("RGBA", (width, self.top + height + 8 + 18 * len(self.notes)), "white")
        self.draw = ImageDraw.Draw(self.img)
        for j, line in enumerate(self.titles):
            self.draw.text((12, 6 + 24 * j), line, fill="black", font=self.f_title)
        for j, line in enumerate(self.notes):
            self.draw.text((12, self.top + height + 4 + 18 * j), line, fill=(70, 70, 70), font=self.f_tick)

    def panel(self, box, xlim, ylim, xlabel="", ylabel="", title="", xticks=None, yticks=None) -> "Panel":
        """A panel in ``box`` (fractions of the plotting area: left, top, right, bottom) with axes."""
        x0, y0, x1, y1 = self.area
        w, h = x1 - x0, y1 - y0
        px = (x0 + box[0] * w + 70, y0 + box[1] * h + 28, x0 + box[2] * w - 20, y0 + box[3] * h - 48)
        return Panel(self, px, xlim, ylim, xlabel, ylabel, title, xticks, yticks)

    def legend(self, items, x=None, y=None) -> None:
        """``items``: (label, colour) or (label, colour, "line"|"point"|"dash"|"diamond"), in a row at the top right."""
        widths = [40 + self.draw.textlength(it[0], font=self.f_tick) for it in items]
        x = self.img.width - 16 - sum(widths) if x is None else x
        y = self.top - 22 if y is None else y
        for it, wd in zip(items, widths):
            label, color, kind = (it + ("line",))[:3]
            if kind == "point":
                self.draw.ellipse([x + 8, y + 4, x + 16, y + 12], fill=color)
            elif kind == "diamond":
                self.draw.polygon([(x + 12, y + 2), (x + 18, y + 8), (x + 12, y + 14), (x + 6, y + 8)], fill=color)
            else:
                dash_line(self.draw, (x, y + 8), (x + 24, y + 8), color, 3, dash=kind == "dash")
            self.draw.text((x + 30, y), label, fill="black", font=self.f_tick)
            x += wd

    def save(self, path) -> None:
        self.img.convert("RGB").save(path)


def dash_line(draw, a, b, color, width=2, dash=False, on=8, off=5) -> None:
    if not dash:
        draw.line([a, b], fill=color, width=width)
        return
    length = math.hypot(b[0] - a[0], b[1] - a[1])
    t = 0.0
    while t < length:
        s, e = t / length, min(t + on, length) / length
        draw.line([(a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1])),
                   (a[0] + e * (b[0] - a[0]), a[1] + e * (b[1] - a[1]))], fill=color, width=width)
        t += on + off


class Panel:
    """Axes in a Figure: ``to_px`` maps data to pixels; the frame, ticks, grid and labels are drawn
    at construction, the data by the methods below."""

    def __init__(self, fig, px, xlim, ylim, xlabel, ylabel, title, xticks=None, yticks=None):
        self.fig, self.draw = fig, fig.draw
        self.left, self.upper, self.right, self.lower = px
        self.xlim = (float(xlim[0]), float(xlim[1]) if xlim[1] > xlim[0] else float(xlim[0]) + 1.0)
        self.ylim = (float(ylim[0]), float(ylim[1]) if ylim[1] > ylim[0] else float(ylim[0]) + 1.0)
        d, ft = self.draw, fig.f_tick
        xt = nice_ticks(*self.xlim, 6) if xticks is None else xticks
        yt = nice_ticks(*self.ylim, 5) if yticks is None else yticks
        for v in yt:
            if self.ylim[0] - 1e-9 <= v <= self.ylim[1] + 1e-9:
                _, y = self.to_px(self.xlim[0], v)
                d.line([(self.left, y), (self.right, y)], fill=(228, 228, 228))
                d.line([(self.left - 5, y), (self.left, y)], fill="black")
                text = _tick_text(v)
                d.text((self.left - 8 - d.textlength(text, font=ft), y - 7), text, fill="black", font=ft)
        for v in xt:
            if self.xlim[0] - 1e-9 <= v <= self.xlim[1] + 1e-9:
                x, _ = self.to_px(v, self.ylim[0])
                d.line([(x, self.upper), (x, self.lower)], fill=(228, 228, 228))
                d.line([(x, self.lower), (x, self.lower + 5)], fill="black")
                text = _tick_text(v)
                d.text((x - d.textlength(text, font=ft) / 2, self.lower + 7), text, fill="black", font=ft)
        d.rectangle([self.left, self.upper, self.right, self.lower], outline="black")
        if xlabel:
            d.text(((self.left + self.right - d.textlength(xlabel, font=ft)) / 2, self.lower + 24), xlabel,
                   fill="black", font=ft)
        if ylabel or title:
            d.text((self.left - 60, self.upper - 24), title or ylabel, fill="black", font=fig.f_label)

    def to_px(self, x, y):
        (x0, x1), (y0, y1) = self.xlim, self.ylim
        return (self.left + (x - x0) / (x1 - x0) * (self.right - self.left),
                self.lower - (y - y0) / (y1 - y0) * (self.lower - self.upper))

    def _clip(self, p):
        return (min(max(p[0], self.left), self.right), min(max(p[1], self.upper), self.lower))

    def line(self, xs, ys, color, width=2, dash=False) -> None:
        """A polyline; None/NaN values break it into pieces."""
        piece = []
        for x, y in list(zip(xs, ys)) + [(None, None)]:
            if x is None or y is None or not (math.isfinite(x) and math.isfinite(y)):
                if len(piece) == 1:
                    self.draw.ellipse([piece[0][0] - 2, piece[0][1] - 2, piece[0][0] + 2, piece[0][1] + 2], fill=color)
                for a, b in zip(piece, piece[1:]):
                    dash_line(self.draw, a, b, color, width, dash)
                piece = []
            else:
                piece.append(self._clip(self.to_px(x, y)))

    def band(self, xs, lo, hi, color, alpha=60) -> None:
        """A translucent band between ``lo`` and ``hi`` (finite values only)."""
        from PIL import Image, ImageDraw
        pts = [(x, a, b) for x, a, b in zip(xs, lo, hi) if all(v is not None and math.isfinite(v) for v in (x, a, b))]
        if len(pts) < 2:
            return
        poly = [self._clip(self.to_px(x, b)) for x, _, b in pts] + [self._clip(self.to_px(x, a)) for x, a, _ in reversed(pts)]
        layer = Image.new("RGBA", self.fig.img.size, (0, 0, 0, 0))
        ImageDraw.Draw(layer).polygon(poly, fill=tuple(color) + (alpha,))
        self.fig.img.alpha_composite(layer)

    def points(self, xs, ys, colors, r=2) -> None:
        """Dots; ``colors`` one RGB for all, or (N, 3)."""
        c = np.asarray(colors)
        for i, (x, y) in enumerate(zip(xs, ys)):
            if math.isfinite(x) and math.isfinite(y):
                px, py = self._clip(self.to_px(x, y))
                col = tuple(int(v) for v in (c[i] if c.ndim == 2 else c))
                self.draw.ellipse([px - r, py - r, px + r, py + r], fill=col)

    def diamond(self, x, y, color, label="") -> None:
        px, py = self._clip(self.to_px(x, y))
        self.draw.polygon([(px, py - 7), (px + 7, py), (px, py + 7), (px - 7, py)], fill=color)
        if label:
            tw = self.draw.textlength(label, font=self.fig.f_tick)
            ty = py - 24 if py - 24 > self.upper else py + 10
            self.draw.text((px - tw - 6, ty), label, fill=color, font=self.fig.f_tick)

    def heatmap(self, grid) -> None:
        """``grid`` (H, W) of values in [0, 1] over the whole panel, row 0 at the TOP (largest y);
        colours by ``colormap``."""
        from PIL import Image
        rgb = colormap(grid)
        w, h = int(round(self.right - self.left)) - 1, int(round(self.lower - self.upper)) - 1
        tile = Image.fromarray(rgb, "RGB").resize((max(w, 1), max(h, 1)), Image.NEAREST)
        self.fig.img.paste(tile, (int(round(self.left)) + 1, int(round(self.upper)) + 1))

    def text(self, x, y, text, color=(40, 40, 40)) -> None:
        """Text at data coordinates (its top left)."""
        px, py = self.to_px(x, y)
        self.draw.text((px, py), text, fill=color, font=self.fig.f_tick)


def colorbar(fig: Figure, box, vmin: float, vmax: float, label: str) -> None:
    """A vertical colour bar in ``box`` (fractions, as ``Figure.panel``) from vmin to vmax."""
    p = fig.panel(box, (0, 1), (vmin, vmax), ylabel=label, xticks=[])
    p.heatmap(np.linspace(1, 0, 64)[:, None])
