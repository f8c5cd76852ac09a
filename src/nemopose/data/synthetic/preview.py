"""A contact sheet of a prepared dataset: one test image per category at L0-L3."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from ..format import read_manifest, read_records

__all__ = ["preview_sheet"]


def preview_sheet(root, out_path, index: int = 0, tile_size=(150, 390), outline: bool = False) -> Path:
    """Save a JPEG grid: rows are categories, columns the levels ``test``, ``test_L1..L3``.

    Args:
        root: a prepared dataset (any, not only synthetic) with those splits.
        out_path: where to write the image (``.jpg`` or ``.png``).
        index: which test record of each category to show.
        tile_size: ``(H, W)`` box each image is fitted into (aspect ratio kept).
        outline: draw the occluder mask's outline in yellow on the occluded images.
    """
    root = Path(root)
    manifest = read_manifest(root)
    splits = ("test", "test_L1", "test_L2", "test_L3")
    rows = []
    for category in sorted(manifest.categories):
        tiles = []
        for split in splits:
            records = read_records(root / category / split / "records.jsonl")
            if not records:
                continue
            r = records[min(index, len(records) - 1)]
            image = Image.open(root / category / r.image).convert("RGB")
            if outline and r.occluder_mask:
                mask = np.asarray(Image.open(root / category / r.occluder_mask).convert("L")) > 0
                edge = mask & ~np.pad(mask, 1)[2:, 1:-1] | mask & ~np.pad(mask, 1)[:-2, 1:-1]
                edge |= mask & ~np.pad(mask, 1)[1:-1, 2:] | mask & ~np.pad(mask, 1)[1:-1, :-2]
                arr = np.array(image)
                arr[edge] = (255, 230, 0)
                image = Image.fromarray(arr)
            th, tw = tile_size
            f = min(th / image.height, tw / image.width)
            small = image.resize(
                (max(1, round(image.width * f)), max(1, round(image.height * f))), Image.Resampling.BILINEAR
            )
            tile = Image.new("RGB", (tw, th), (255, 255, 255))
            tile.paste(small, ((tw - small.width) // 2, (th - small.height) // 2))
            label = f"{category} L{r.level}" + (f" {100 * (r.occlusion or 0):.0f}%" if r.level else "")
            draw = ImageDraw.Draw(tile)
            draw.rectangle([0, 0, 8 + 7 * len(label), 14], fill=(0, 0, 0))
            draw.text((4, 2), label, fill=(255, 255, 255))
            tiles.append(tile)
        if tiles:
            rows.append(tiles)
    if not rows:
        raise ValueError(f"{root}: no test images to show")
    gap = 4
    th, tw = tile_size
    sheet = Image.new("RGB", (len(splits) * (tw + gap) - gap, len(rows) * (th + gap) - gap), (255, 255, 255))
    for k, row in enumerate(rows):
        for j, tile in enumerate(row):
            sheet.paste(tile, (j * (tw + gap), k * (th + gap)))
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out_path, quality=90)
    return out_path
