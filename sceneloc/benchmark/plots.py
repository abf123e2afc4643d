"""Benchmark plots drawn with OpenCV (matplotlib is not a dependency): cumulative error curves and top views.

Every plot has axes with tick labels, axis titles and a legend. PNGs are written atomically.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from sceneloc.files import write_bytes_atomic

# BGR colours, distinguishable and readable on white.
PALETTE = ((200, 90, 20), (30, 120, 230), (60, 160, 40), (160, 40, 160), (40, 40, 200), (120, 120, 0))
GT_COLOUR = (90, 90, 90)
FONT = cv2.FONT_HERSHEY_SIMPLEX


def nice_ticks(lo: float, hi: float, target: int = 6) -> np.ndarray:
    """Round tick values (1, 2, 5 x 10^k steps) covering [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(1, target)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    start = math.ceil(lo / step - 1e-9) * step
    ticks = np.arange(start, hi + step * 1e-6, step)
    return np.round(ticks, 10)


def _fmt(v: float) -> str:
    return f"{v:.10g}" if abs(v) >= 1e-9 else "0"


class Axes:
    """A data rectangle mapped onto a pixel rectangle of a white canvas."""

    def __init__(self, canvas: np.ndarray, rect: tuple[int, int, int, int], xlim: tuple[float, float],
                 ylim: tuple[float, float]):
        self.img = canvas
        self.x0, self.y0, self.x1, self.y1 = rect  # pixel box: left, top, right, bottom
        self.xlim, self.ylim = xlim, ylim

    def px(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.asarray(x, float), np.asarray(y, float)
        u = self.x0 + (x - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * (self.x1 - self.x0)
        v = self.y1 - (y - self.ylim[0]) / (self.ylim[1] - self.ylim[0]) * (self.y1 - self.y0)
        return np.stack([u, v], -1)

    def frame(self, xlabel: str, ylabel: str, title: str, xticks=None, yticks=None, grid: bool = True,
              xfmt=None, yfmt=None) -> None:
        """Ticks, grid, labels and title; ``xfmt``/``yfmt`` label a tick value (log axes: ``10 ** t``)."""
        img = self.img
        xfmt, yfmt = xfmt or _fmt, yfmt or _fmt
        xticks = nice_ticks(*self.xlim) if xticks is None else xticks
        yticks = nice_ticks(*self.ylim) if yticks is None else yticks
        for t in xticks:
            if not self.xlim[0] - 1e-9 <= t <= self.xlim[1] + 1e-9:
                continue
            u = int(round(self.px(t, self.ylim[0])[0]))
            if grid:
                cv2.line(img, (u, self.y0), (u, self.y1), (225, 225, 225), 1)
            cv2.line(img, (u, self.y1), (u, self.y1 + 6), (0, 0, 0), 1)
            s = xfmt(t)
            (w, h), _ = cv2.getTextSize(s, FONT, 0.45, 1)
            cv2.putText(img, s, (u - w // 2, self.y1 + 10 + h), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        for t in yticks:
            if not self.ylim[0] - 1e-9 <= t <= self.ylim[1] + 1e-9:
                continue
            v = int(round(self.px(self.xlim[0], t)[1]))
            if grid:
                cv2.line(img, (self.x0, v), (self.x1, v), (225, 225, 225), 1)
            cv2.line(img, (self.x0 - 6, v), (self.x0, v), (0, 0, 0), 1)
            s = yfmt(t)
            (w, h), _ = cv2.getTextSize(s, FONT, 0.45, 1)
            cv2.putText(img, s, (self.x0 - 10 - w, v + h // 2), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.rectangle(img, (self.x0, self.y0), (self.x1, self.y1), (0, 0, 0), 1)
        (w, h), _ = cv2.getTextSize(xlabel, FONT, 0.55, 1)
        cv2.putText(img, xlabel, ((self.x0 + self.x1 - w) // 2, self.y1 + 48), FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        (w, h), _ = cv2.getTextSize(ylabel, FONT, 0.55, 1)
        label = np.full((h + 10, w + 4, 3), 255, np.uint8)  # vertical axis title: draw, then rotate
        cv2.putText(label, ylabel, (2, h + 2), FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        label = cv2.rotate(label, cv2.ROTATE_90_COUNTERCLOCKWISE)
        lh, lw = label.shape[:2]
        top = max(0, (self.y0 + self.y1 - lh) // 2)
        left = max(0, self.x0 - 75)
        lh = min(lh, img.shape[0] - top)
        img[top:top + lh, left:left + lw] = np.minimum(img[top:top + lh, left:left + lw], label[:lh])
        (w, h), _ = cv2.getTextSize(title, FONT, 0.65, 2)
        cv2.putText(img, title, ((self.x0 + self.x1 - w) // 2, self.y0 - 14), FONT, 0.65, (0, 0, 0), 2, cv2.LINE_AA)

    def polyline(self, x, y, colour, thickness: int = 2) -> None:
        pts = self.px(x, y)
        ok = np.all(np.isfinite(pts), 1)
        if ok.sum() >= 2:
            pts = np.round(pts[ok]).astype(np.int32)
            cv2.polylines(self.img, [pts], False, colour, thickness, cv2.LINE_AA)

    def dots(self, x, y, colour, radius: int = 2) -> None:
        for u, v in self.px(x, y):
            if math.isfinite(u) and math.isfinite(v):
                cv2.circle(self.img, (int(round(u)), int(round(v))), radius, colour, -1, cv2.LINE_AA)

    def legend(self, entries: Sequence[tuple[str, tuple[int, int, int], str]], corner: str = "br") -> None:
        """Entries (label, colour, 'line' | 'dot') in a boxed legend inside a corner of the axes."""
        sizes = [cv2.getTextSize(lbl, FONT, 0.5, 1)[0] for lbl, _, _ in entries]
        w = max(s[0] for s in sizes) + 50
        row = 22
        h = row * len(entries) + 10
        left = self.x1 - w - 10 if corner[1] == "r" else self.x0 + 10
        top = self.y1 - h - 10 if corner[0] == "b" else self.y0 + 10
        cv2.rectangle(self.img, (left, top), (left + w, top + h), (255, 255, 255), -1)
        cv2.rectangle(self.img, (left, top), (left + w, top + h), (0, 0, 0), 1)
        for i, (lbl, colour, kind) in enumerate(entries):
            y = top + 5 + row * i + row // 2
            if kind == "line":
                cv2.line(self.img, (left + 8, y), (left + 36, y), colour, 2, cv2.LINE_AA)
            else:
                cv2.circle(self.img, (left + 22, y), 4, colour, -1, cv2.LINE_AA)
            cv2.putText(self.img, lbl, (left + 44, y + 5), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)


def write_png(path: str | Path, img: np.ndarray) -> None:
    """Encode and write a PNG atomically (temp file + rename)."""
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    write_bytes_atomic(path, buf.tobytes())


def _colour(label: str, i: int, colours: dict | None) -> tuple[int, int, int]:
    return (colours or {}).get(label, PALETTE[i % len(PALETTE)])


def cumulative_plot(errors: dict[str, np.ndarray], x_max: float, xlabel: str, title: str,
                    size: tuple[int, int] = (760, 520), colours: dict | None = None) -> np.ndarray:
    """Fraction of frames (%) with an error <= x, one curve per label; infinite errors (failures) never count."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    ax = Axes(img, (95, 50, w - 25, h - 75), (0.0, x_max), (0.0, 100.0))
    ax.frame(xlabel, "frames within error (%)", title, yticks=np.arange(0, 101, 20))
    entries = []
    for i, (label, err) in enumerate(errors.items()):
        colour = _colour(label, i, colours)
        e = np.sort(np.asarray(err, float))
        n = len(e)
        finite = e[np.isfinite(e)]
        xs = np.linspace(0, x_max, 400)
        frac = np.searchsorted(finite, xs, side="right") / max(n, 1) * 100.0
        ax.polyline(xs, frac, colour)
        entries.append((f"{label} ({n - len(finite)} failed of {n})", colour, "line"))
    if entries:
        ax.legend(entries, "br")
    return img


def horizontal_axes(centers_n3: np.ndarray) -> tuple[int, int]:
    """The two world axes to plot from above: drop the one along which camera centres vary least.

    Hand-held trajectories stay at about eye height, so this finds "up" for z-up synthetic scenes and for
    7-Scenes (whose KinectFusion world frame has y roughly down) alike.
    """
    c = np.asarray(centers_n3, float)
    c = c[np.all(np.isfinite(c), 1)]
    up = int(np.argmin(np.var(c, 0))) if len(c) > 1 else 2
    a, b = [i for i in range(3) if i != up]
    return a, b


def top_view(gt_xy: np.ndarray, est_xy: dict[str, np.ndarray], title: str, axes_names: tuple[str, str] = ("x", "y"),
             size: int = 720, colours: dict | None = None) -> np.ndarray:
    """Camera centres seen from above: the ground-truth path and each method's estimates (NaN rows = failures).

    Equal scale on both axes; the extent covers the ground truth with a margin, so that a wild estimate
    does not shrink the picture to a dot (estimates outside are clipped to the border).
    """
    gt_xy = np.asarray(gt_xy, float)
    lo, hi = np.nanmin(gt_xy, 0), np.nanmax(gt_xy, 0)
    span = float(max(hi - lo)) * 1.25 + 0.2
    mid = (lo + hi) / 2
    xlim = (mid[0] - span / 2, mid[0] + span / 2)
    ylim = (mid[1] - span / 2, mid[1] + span / 2)
    img = np.full((size + 70, size + 40, 3), 255, np.uint8)
    ax = Axes(img, (95, 50, size + 15, size - 30 + 20), xlim, ylim)
    # keep the data aspect equal to the pixel aspect
    px_w, px_h = ax.x1 - ax.x0, ax.y1 - ax.y0
    if px_w > px_h:
        ax.x1 = ax.x0 + px_h
    else:
        ax.y0 = ax.y1 - px_w
    ax.frame(f"{axes_names[0]} (m)", f"{axes_names[1]} (m)", title)
    entries = [("ground truth", GT_COLOUR, "line")]
    for i, (label, xy) in enumerate(est_xy.items()):
        colour = _colour(label, i, colours)
        xy = np.asarray(xy, float)
        ok = np.all(np.isfinite(xy), 1)
        clipped = np.stack([np.clip(xy[ok, 0], *xlim), np.clip(xy[ok, 1], *ylim)], 1)
        ax.dots(clipped[:, 0], clipped[:, 1], colour, 3)
        entries.append((f"{label} ({int(ok.sum())} of {len(xy)} localized)", colour, "dot"))
    # the ground truth goes on top, thin, so that it stays visible under accurate estimates
    ax.polyline(gt_xy[:, 0], gt_xy[:, 1], GT_COLOUR, 1)
    ax.legend(entries, "tr")
    return img
