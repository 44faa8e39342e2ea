"""Render msgbench's own scenes after reset (seed 0) to docs/tasks/<task>.png, 512x512.

    .venv/bin/python scripts/render_tasks.py [TASK ...]
"""

from __future__ import annotations

import argparse
import pathlib

from PIL import Image

from msgbench.tasks.env import make_env
from msgbench.tasks.registry import get_task

OUT = pathlib.Path(__file__).resolve().parent.parent / "docs" / "tasks"
FILES = {"OpenDrawer": "open_drawer.png", "TurnTap": "turn_tap.png"}


def render(name: str, seed: int = 0) -> pathlib.Path:
    env = make_env(get_task(name), render=True, human_render_camera_configs=dict(width=512, height=512))
    try:
        env.reset(seed=seed)
        rgb = env.render()[0].cpu().numpy()  # (512, 512, 3) uint8
    finally:
        env.close()
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / FILES.get(name, f"{name.lower()}.png")
    Image.fromarray(rgb).quantize(colors=128).save(path, optimize=True)  # small files
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tasks", nargs="*", default=list(FILES), help="task names (default: %(default)s)")
    for name in parser.parse_args().tasks:
        print(render(name))


if __name__ == "__main__":
    main()
