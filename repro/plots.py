"""Figures for docs/results.md, drawn with Pillow alone (the stages need no plotting library).

Two charts cover every experiment: grouped bars (success of several policies per task) and lines
(success against history length, number of samples, or training minutes). Values are rates in [0, 1]
unless ymax says otherwise; None is drawn as a gap and labelled "n/a".
"""
from __future__ import annotations

import io
import math

from PIL import Image, ImageDraw, ImageFont

import cli

PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127)]
W, H, LEFT, RIGHT, TOP, BOTTOM = 760, 430, 60, 190, 52, 50  # canvas and margins in pixels


def _font(size=13):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # an old Pillow without scalable default font
        return ImageFont.load_default()


def _axes(draw, title, ylabel, ymax, ticks=5):
    font = _font()
    draw.text((LEFT, 10), title, fill="black", font=_font(15))
    x0, y0, x1, y1 = LEFT, H - BOTTOM, W - RIGHT, TOP
    raw = ymax / ticks  # grid at multiples of a round step, so that a label names its line's height
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10)), key=lambda s: abs(s - raw))
    for i in range(int(ymax / step + 1e-9) + 1):
        y = y0 - (y0 - y1) * i * step / ymax
        draw.line([(x0, y), (x1, y)], fill=(225, 225, 225))
        draw.text((x0 - 8, y), f"{i * step:g}", fill="black", font=font, anchor="rm")
    draw.line([(x0, y0), (x1, y0)], fill="black")
    draw.line([(x0, y0), (x0, y1)], fill="black")
    draw.text((x0, y1 - 6), ylabel, fill="black", font=font, anchor="lb")
    return x0, y0, x1, y1


def _canvas(names):
    """A white W x H canvas, widened to the right when the longest legend name would not fit in the right
    margin (the plot area keeps its size and place). -> (image, draw)"""
    need = 33 + max((_font().getlength(n) for n in names), default=0) + 8  # swatch, gap, text, border
    img = Image.new("RGB", (W + max(0, math.ceil(need - RIGHT)), H), "white")
    return img, ImageDraw.Draw(img)


def _legend(draw, names):
    font = _font()
    for i, name in enumerate(names):
        y = TOP + 6 + 20 * i
        draw.rectangle([W - RIGHT + 15, y, W - RIGHT + 27, y + 12], fill=PALETTE[i % len(PALETTE)])
        draw.text((W - RIGHT + 33, y + 6), name, fill="black", font=font, anchor="lm")


def _save(img, path):
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=True)
    cli.atomic_write_bytes(path, buf.getvalue())


def bars(path, title, groups: dict, ylabel="success rate", ymax=1.0, refs=None, ref_label="paper", hline=None):
    """groups {group label: {series name: value or None}} -> grouped bar chart PNG. refs, in the same
    layout, draws a black tick across each bar at a reference value (the paper's number); hline, a dashed
    line across the chart (the expert's ratio, 1)."""
    series = list(dict.fromkeys(s for g in groups.values() for s in g))
    img, draw = _canvas(series)
    x0, y0, x1, y1 = _axes(draw, title, ylabel, ymax)
    gw = (x1 - x0) / max(1, len(groups))
    bw = gw * 0.8 / max(1, len(series))
    font = _font(11)
    for gi, (glabel, vals) in enumerate(groups.items()):
        gx = x0 + gi * gw + gw * 0.1
        draw.text((x0 + (gi + 0.5) * gw, y0 + 8), glabel, fill="black", font=_font(), anchor="mt")
        for si, name in enumerate(series):
            v, bx = vals.get(name), gx + si * bw
            if v is None:
                draw.text((bx + bw / 2, y0 - 4), "n/a", fill="gray", font=font, anchor="mb")
                continue
            top = y0 - (y0 - y1) * min(v, ymax) / ymax
            draw.rectangle([bx + 1, top, bx + bw - 1, y0], fill=PALETTE[si % len(PALETTE)])
            draw.text((bx + bw / 2, top - 2), f"{v:.2f}", fill="black", font=font, anchor="mb")
        for si, name in enumerate(series):
            ref, bx = (refs or {}).get(glabel, {}).get(name), gx + si * bw
            if ref is not None:
                y = y0 - (y0 - y1) * min(ref, ymax) / ymax
                draw.line([(bx - 1, y), (bx + bw + 1, y)], fill="black", width=3)
    if hline is not None:
        y = y0 - (y0 - y1) * min(hline, ymax) / ymax
        for x in range(int(x0), int(x1), 12):
            draw.line([(x, y), (min(x + 6, x1), y)], fill="black", width=1)
    _legend(draw, series)
    if refs:
        y = TOP + 6 + 20 * len(series)
        draw.line([(W - RIGHT + 13, y + 6), (W - RIGHT + 29, y + 6)], fill="black", width=3)
        draw.text((W - RIGHT + 33, y + 6), ref_label, fill="black", font=_font(), anchor="lm")
    _save(img, path)


def lines(path, title, series: dict, xlabel, ylabel="success rate", ymax=1.0, log_x=False, ticks=None):
    """series {name: [(x, y or None), ...]} -> line chart PNG; x positions spaced evenly by rank when log_x.
    ticks: the x values labelled (default: every x of the data); the axis spans both."""
    img, draw = _canvas(series)
    x0, y0, x1, y1 = _axes(draw, title, ylabel, ymax)
    xs = sorted({x for pts in series.values() for x, _ in pts})
    ticks = xs if ticks is None else sorted(ticks)
    span = sorted(set(xs) | set(ticks))
    f = (lambda x: math.log(x)) if log_x else (lambda x: x)
    lo, hi = (f(span[0]), f(span[-1])) if span else (0, 1)
    px = lambda x: x0 + 20 + (x1 - x0 - 40) * ((f(x) - lo) / (hi - lo) if hi > lo else 0.5)
    py = lambda y: y0 - (y0 - y1) * min(y, ymax) / ymax
    font = _font()
    for x in ticks:
        draw.text((px(x), y0 + 6), f"{x:g}", fill="black", font=font, anchor="mt")
    draw.text(((x0 + x1) / 2, y0 + 26), xlabel, fill="black", font=font, anchor="mt")
    for si, (name, pts) in enumerate(series.items()):
        colour = PALETTE[si % len(PALETTE)]
        pts = sorted((x, y) for x, y in pts if y is not None)
        if len(pts) > 1:
            draw.line([(px(x), py(y)) for x, y in pts], fill=colour, width=3)
        for x, y in pts:
            draw.ellipse([px(x) - 4, py(y) - 4, px(x) + 4, py(y) + 4], fill=colour)
    _legend(draw, list(series))
    _save(img, path)
