"""Render one libero_10 frame clean and under each test-time perturbation, as a labelled grid.

    .venv/bin/python scripts/perturbation_grid.py [--task 0] [--init-state 0] [--out PNG]

Columns: clean, smudge, defocus, gray_table, cold, warm (default strengths); rows: agentview, wrist. Each
frame is what the policy receives right after ``reset`` (the wait steps included), shown at ``--zoom`` times
its size with nearest-neighbour upscaling so the pixels the policy sees are visible.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from mapvla.envs.libero.env import LiberoConfig, LiberoEnv
from mapvla.envs.perturbations import PERTURBATIONS, get_perturbation


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()


def render_frames(task: int, init_state: int, image_size: int, seed: int) -> tuple[str, dict]:
    env = LiberoEnv(LiberoConfig(task_id=task, image_size=image_size))
    frames = {}
    try:
        for name in PERTURBATIONS:
            env.perturbation = get_perturbation(name)
            frames[name] = env.reset(init_state=init_state, seed=seed).images
            print(f"rendered {name}", flush=True)
    finally:
        env.close()
    return env.instruction, frames


def make_grid(frames: dict, title: str, zoom: int = 2, cameras=("agentview", "wrist")) -> Image.Image:
    names = list(frames)
    size = next(iter(frames.values()))[cameras[0]].shape[0] * zoom
    pad, head, side, top = 6, 30, 100, 34
    width = side + len(names) * (size + pad) + pad
    height = top + head + len(cameras) * (size + pad) + pad
    canvas = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    draw.text((pad, 8), title, fill=(0, 0, 0), font=_font(16))
    label = _font(18)
    for j, name in enumerate(names):
        x = side + pad + j * (size + pad)
        text = "clean" if name == "none" else name
        tw = draw.textlength(text, font=label)
        draw.text((x + (size - tw) / 2, top + 4), text, fill=(0, 0, 0), font=label)
        for i, cam in enumerate(cameras):
            y = top + head + i * (size + pad)
            img = np.repeat(np.repeat(frames[name][cam], zoom, axis=0), zoom, axis=1)
            canvas.paste(Image.fromarray(img), (x, y))
    for i, cam in enumerate(cameras):
        y = top + head + i * (size + pad) + size // 2 - 10
        draw.text((pad, y), cam, fill=(0, 0, 0), font=label)
    return canvas


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--init-state", type=int, default=0)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--zoom", type=int, default=2)
    ap.add_argument("--out", default="results/perturbations_grid.png")
    args = ap.parse_args()
    instruction, frames = render_frames(args.task, args.init_state, args.image_size, args.seed)
    title = (
        f"libero_10 task {args.task}, init state {args.init_state}, seed {args.seed}, "
        f"{args.image_size}x{args.image_size} (shown x{args.zoom}): {instruction}"
    )
    grid = make_grid(frames, title, zoom=args.zoom)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    grid.save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
