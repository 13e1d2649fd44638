"""Draw assets/pipeline.png: the three training stages, the evaluation, and the files between them.

The README's picture of the pipeline is generated, not hand-drawn, so that it is redrawn when the
pipeline changes: repro/test_repro.py checks that every file it names is one a real (tiny) run writes,
that every file such a run writes is in it, and that the committed PNG is what this module draws. It
shows no timings: those change with the machine, and the README's tables say them.

Reads   nothing (Pillow and its bundled font only)
Writes  assets/pipeline.png of the repository (--out: elsewhere)

    python -m repro.diagram      # from the repository root
"""
from __future__ import annotations

import io
import math
import os
import sys
from dataclasses import dataclass, field

from PIL import Image, ImageDraw, ImageFont

import cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository: assets/ lives there
# (script, role, two lines on what it does)
STAGES = [
    ("data.py", "demos", ("noisy scripted expert,", "100 successful episodes")),
    ("encoder.py", "stage 1", ("compact ResNet trained", "inside a 2-frame policy")),
    ("cache.py", "stage 2", ("frozen encoder embeds", "every demo frame once")),
    ("head.py", "stage 3", ("16-frame PTP head", "trained on the cache")),
    ("infer.py", "test time", ("B candidates per query,", "PTP self-verification")),
]
# What stage i writes under runs/<task>/: (file names, <...> standing for a part that varies; the box's text)
ARTEFACTS = [
    (["demos.npz", "demo.gif"], "demos.npz, demo.gif"),
    (["encoder.pt"], "encoder.pt"),
    (["cache.npz"], "cache.npz"),
    (["head_<name>.pt"], "head_<name>.pt"),
    (["eval_<name>_<B>.json", "eval_<name>_<B>.npz", "eval_<name>_<B>_ep<i>_<result>.gif"], "eval_*.json, .npz, .gif"),
]
# Inputs beyond the previous stage's artefact: (artefact index, stage index, what is read)
SIDE_INPUTS = [(0, 2, "frames"), (0, 3, "actions, proprio"), (1, 4, "the same encoder, on live frames")]

STAGE_COLOURS = {"demos": ("#e6f0dc", "#5d8a3c"), "test time": ("#f8e7d4", "#b8702a")}
TRAIN_COLOURS = ("#dce7f7", "#356ab3")     # the three training stages
FILE_COLOURS = ("#f1f1f1", "#8a8a8a")
INK, LINE = "#222222", "#555555"
W, H = 1560, 520                           # canvas (px)
LEFT, BOX_W, GAP = 30, 226, 62             # stage boxes: left margin, width, gap between two
STAGE_Y, STAGE_H = 70, 126                 # top and height of the stage row
FILE_Y, FILE_H, FILE_W = 284, 50, 212      # the artefact row, each box centred on a gap between two stages
DEMOS_LANE, ENCODER_LANE = 392, 436        # y of the two lanes that carry the side inputs


@dataclass
class Config:
    """Draw the pipeline diagram."""
    out: str = field(default="", metadata={"help": "where to write the PNG (default: the repository's "
                                                   "assets/pipeline.png)"})


def font(size: int):
    return ImageFont.load_default(size=size)  # Pillow's bundled FreeType font: the same on every machine


def arrow(d: ImageDraw.ImageDraw, points, head=True, width=3, halo=False):
    """A polyline through `points`, with an arrowhead at the end. halo: a white border first, so the
    line visibly passes over the lines it crosses."""
    if halo:
        d.line(points, fill="white", width=width + 10)
    d.line(points, fill=LINE, width=width, joint="curve")
    if head:
        (x0, y0), (x1, y1) = points[-2], points[-1]
        n = math.hypot(x1 - x0, y1 - y0)
        ux, uy = (x1 - x0) / n, (y1 - y0) / n              # unit vector along the last segment
        s, w = 11, 6                                       # arrowhead length and half-width (px)
        d.polygon([(x1, y1), (x1 - s * ux - w * uy, y1 - s * uy + w * ux),
                   (x1 - s * ux + w * uy, y1 - s * uy - w * ux)], fill=LINE)


def draw() -> Image.Image:
    im = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(im)
    d.text((LEFT, 20), "Three training stages, the evaluation, and the files between them (all in runs/<task>/)",
           font=font(24), fill=INK, stroke_width=1, stroke_fill=INK)
    left = [LEFT + i * (BOX_W + GAP) for i in range(len(STAGES))]           # x of each stage box
    centre = [x + BOX_W // 2 for x in left]
    file_x = [x + BOX_W + GAP // 2 for x in left]                            # centre of each artefact box
    bottom, file_bottom = STAGE_Y + STAGE_H, FILE_Y + FILE_H

    # the side inputs first, so that the main arrows and the boxes are drawn over them
    lanes = {0: DEMOS_LANE, 1: ENCODER_LANE}
    for src, dst, what in sorted(SIDE_INPUTS, key=lambda s: -s[0]):  # encoder.pt's lane, then demos' over it
        y = lanes[src]
        arrow(d, [(file_x[src], file_bottom), (file_x[src], y), (centre[dst], y), (centre[dst], bottom)],
              halo=src == 0)
        if src == 0:  # beside the line that rises into the stage
            d.text((centre[dst] + 8, y - 12), what, font=font(17), fill=LINE, anchor="ls")
        else:         # along the lane, before it rises (the canvas ends right of the last stage)
            d.text((centre[dst] - 14, y - 10), what, font=font(17), fill=LINE, anchor="rs")
    # each stage writes its artefact, which the next stage reads
    for i in range(len(STAGES)):
        arrow(d, [(file_x[i] - 40, bottom), (file_x[i] - 40, FILE_Y)])
        if i + 1 < len(STAGES):
            arrow(d, [(file_x[i] + 40, FILE_Y), (file_x[i] + 40, bottom)])

    for x, (script, role, what) in zip(left, STAGES):
        fill, edge = STAGE_COLOURS.get(role, TRAIN_COLOURS)
        d.rounded_rectangle([x, STAGE_Y, x + BOX_W, bottom], radius=14, fill=fill, outline=edge, width=3)
        cx = x + BOX_W // 2
        d.text((cx, STAGE_Y + 24), script, font=font(25), fill=INK, anchor="mm", stroke_width=1, stroke_fill=INK)
        d.text((cx, STAGE_Y + 52), role, font=font(19), fill=edge, anchor="mm", stroke_width=1, stroke_fill=edge)
        for j, line in enumerate(what):
            d.text((cx, STAGE_Y + 80 + 21 * j), line, font=font(17), fill=INK, anchor="mm")
    for cx, (_, label) in zip(file_x, ARTEFACTS):
        fill, edge = FILE_COLOURS
        d.rectangle([cx - FILE_W // 2, FILE_Y, cx + FILE_W // 2, file_bottom], fill=fill, outline=edge, width=2)
        d.text((cx, FILE_Y + FILE_H // 2), label, font=font(18), fill=INK, anchor="mm")

    d.text((LEFT, H - 34), "Rounded boxes: the scripts. Grey boxes: the files they write; each records the hash "
           "of what it was built from.", font=font(17), fill=LINE)
    return im


def main(cfg: Config):
    out = cfg.out or os.path.join(ROOT, "assets", "pipeline.png")
    buf = io.BytesIO()
    draw().save(buf, format="PNG", optimize=True)
    cli.atomic_write_bytes(out, buf.getvalue())
    print(f"wrote {os.path.relpath(out)}")


if __name__ == "__main__":
    sys.argv[0] = "python -m repro.diagram"  # argparse names the command in --help as it is typed
    cli.run_main(main, cli.parse_config(Config))
