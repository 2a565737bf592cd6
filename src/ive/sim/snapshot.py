"""Save a preset scene's camera views as PNG files so a person can look at it (`ive sim snapshot`).

A thin library function over `TabletopEnv`; it knows nothing of the CLI or agents.
"""

from __future__ import annotations

from pathlib import Path

from PIL import Image

from .env import TabletopEnv
from .grid import save_grid_overlay


def save_snapshot(
    out_dir: str | Path,
    preset: str | None = "vima5",
    seed: int = 0,
    n_objects: int = 5,
    image_size: tuple[int, int] = (128, 256),
    grid_scale: int = 4,
    prefix: str = "",
) -> list[Path]:
    """Write ``top.png``, ``front.png`` and ``top_grid.png`` (the labelled A1..E10 grid) into `out_dir`.

    Returns the paths written. `preset=None` draws `n_objects` random objects from `seed`; `prefix`
    is put before each file name (``"vima5_"`` gives ``vima5_top.png``, ...).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with TabletopEnv(preset=preset, n_objects=n_objects, seed=seed, image_size=image_size) as env:
        observation = env.observe()
        paths = []
        for name, view in observation.views.items():
            path = out / f"{prefix}{name}.png"
            Image.fromarray(view.rgb).save(path, optimize=True)
            paths.append(path)
        paths.append(save_grid_overlay(observation.top, out / f"{prefix}top_grid.png", env.workspace, grid_scale))
    return paths
