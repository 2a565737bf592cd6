"""Camera views (and the grid overlay) as PNG image parts for a chat request.

It knows `Observation` and the chat protocol's `ImagePart`; nothing of simulators (the grid overlay
arrives as an array, rendered by whoever owns the world) or of prompts.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from ive.models.base import ImagePart
from ive.world import Observation

VIEW_ORDER = ("top", "front")
"""Views sent first, in this order; any others follow in the observation's order."""


def png_bytes(rgb: np.ndarray) -> bytes:
    """PNG encoding of an (H, W, 3) or (H, W, 4) uint8 image (deterministic for equal arrays)."""
    array = np.asarray(rgb)
    if array.ndim != 3 or array.shape[2] not in (3, 4):
        raise ValueError(f"expected an (H, W, 3) or (H, W, 4) image, got shape {array.shape}")
    if array.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got {array.dtype}")
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(array)).save(buffer, format="PNG")
    return buffer.getvalue()


def view_images(observation: Observation) -> tuple[ImagePart, ...]:
    """Every camera view's RGB image as a PNG part labelled with the view's name (top, front first), as a
    model is shown it: at the observation's `model_views` size when it has them (`--image-size`)."""
    names = [n for n in VIEW_ORDER if n in observation.views]
    names += [n for n in observation.views if n not in names]
    return tuple(ImagePart(png_bytes(observation.model_view(n).rgb), label=n) for n in names)


def grid_image_part(grid_image: np.ndarray) -> ImagePart:
    """The region-grid overlay image as a PNG part labelled ``grid``."""
    return ImagePart(png_bytes(grid_image), label="grid")


def images_note(parts: tuple[ImagePart, ...]) -> str:
    """One line telling the model which image is which: ``Attached images, in order: top view, front view.``"""
    if not parts:
        return ""
    names = [f"{part.label} view" if part.label != "grid" else "grid overlay (region grid cells)" for part in parts]
    return f"Attached images, in order: {', '.join(names)}."


def with_images_note(prompt: str, parts: tuple[ImagePart, ...]) -> str:
    """`prompt` followed by the `images_note` for `parts` (unchanged when there are none)."""
    note = images_note(parts)
    return f"{prompt.rstrip()}\n\n{note}" if note else prompt
