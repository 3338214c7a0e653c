"""`craternav coco`: a run's or dataset's crater rims as COCO object-detection labels, for training detectors.

Each frame is an image, each rim an annotation of the one category "crater": its bounding box, a polygon of the
ellipse for the segmentation (both in COCO's pixel coordinates, whose (0, 0) is the top-left pixel's corner,
clipped to the image), and the exact ellipse ``[x, y, a, b, theta]`` beside them (CONTRACT.md's, whose (0, 0) is
that pixel's centre). The rims
are the frame truth (``craters``: the catalogue's surviving, whole rims in view) or every rim drawn on the DEM in
view (``NNNNNN.drawn.csv``, rims flagged obscured and rims cut by the image border included), each then marked
``surviving`` or not.

References
----------
.. [1] T.-Y. Lin et al., "Microsoft COCO: Common Objects in Context", ECCV 2014; the format of its
   object-detection annotations.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .frames import frame_jsons, read_drawn_rims, read_frame_json
from .io import png_header, write_json

__all__ = ["write_coco", "ellipse_polygon", "clip_polygon", "RIMS"]

#: Which rims :func:`write_coco` labels.
RIMS = ("truth", "drawn")

#: Vertices of each rim's segmentation polygon (before a border clips it), and of the one whose part in the image
#: bounds a rim cut by the border (its box then within 2e-5 a of the exact part's).
POLYGON_VERTICES = 32
BOX_VERTICES = 512


def _half_extents(ellipse) -> np.ndarray:
    """Half the width and height of the box that bounds the ellipse ``(x, y, a, b, theta)``."""
    _, _, a, b, theta = (float(v) for v in ellipse)
    return np.hypot([a * np.cos(theta), a * np.sin(theta)], [b * np.sin(theta), b * np.cos(theta)])


def ellipse_polygon(ellipse, n: int = POLYGON_VERTICES) -> np.ndarray:
    """``n`` points (n, 2) evenly spaced in the ellipse's parameter, on ``(x, y, a, b, theta)``."""
    x, y, a, b, theta = (float(v) for v in ellipse)
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    c, s = np.cos(theta), np.sin(theta)
    return np.column_stack([x + a * np.cos(t) * c - b * np.sin(t) * s, y + a * np.cos(t) * s + b * np.sin(t) * c])


def clip_polygon(poly, width: float, height: float) -> np.ndarray:
    """The part of a convex polygon (n, 2), vertices in order, inside ``[0, width] x [0, height]``: its vertices in
    order (Sutherland-Hodgman, one half-plane at a time), none where it lies outside.

    References
    ----------
    .. [1] I. E. Sutherland, G. W. Hodgman, "Reentrant polygon clipping", Comm. ACM 17(1):32-42, 1974.
    """
    poly = np.asarray(poly, float).reshape(-1, 2)
    for axis, bound, sign in ((0, 0.0, 1.0), (0, width, -1.0), (1, 0.0, 1.0), (1, height, -1.0)):
        if len(poly) == 0:
            break
        d = sign * (poly[:, axis] - bound)  # >= 0 inside
        d_next, nxt = np.roll(d, -1), np.roll(poly, -1, axis=0)
        inside, crosses = d >= 0, (d >= 0) != (d_next >= 0)
        t = np.where(crosses, d / np.where(crosses, d - d_next, 1.0), 0.0)
        hit = poly + t[:, None] * (nxt - poly)
        hit[:, axis] = bound  # exactly on it, not a rounding outside
        # Each vertex inside, then where its edge to the next crosses the bound, in the polygon's order.
        points = np.stack([poly, hit], axis=1).reshape(-1, 2)
        poly = points[np.stack([inside, crosses], axis=1).ravel()]
    return poly


def _rims(frame_json: Path, meta: dict, rims: str) -> list[tuple[object, list[float], bool]]:
    """(crater id, ellipse, surviving) of a frame's rims (``meta`` from `read_frame_json`)."""
    if rims == "truth":
        return [(c["id"], c["ellipse"], True) for c in meta["craters"]]
    name = meta.get("craters_drawn")
    if not name or not isinstance(name, str):
        raise ValueError(f"{frame_json}: expected the key 'craters_drawn' (a frame of this version's render), "
                         f"got {name!r}; use --rims truth")
    path = frame_json.parent / name
    if not path.is_file():
        raise ValueError(f"{frame_json}: expected its drawn rims in {path.name}, which is missing; use --rims truth")
    return read_drawn_rims(path)


def write_coco(run_dir: str | Path, *, rims: str = "truth", min_diameter_px: float = 0.0,
               out: str | Path | None = None) -> tuple[Path, int, int]:
    """Write the COCO labels of the frames under ``run_dir/frames`` to ``out`` (default ``run_dir/coco.json``).

    Parameters
    ----------
    run_dir : path
        A folder that ``craternav run``, ``render`` or ``dataset`` wrote.
    rims : {"truth", "drawn"}
        The frame truth, or every rim drawn on the DEM in view.
    min_diameter_px : float
        Leave out rims whose major axis is shorter than this.
    out : path, optional

    Returns
    -------
    path, images, annotations
    """
    run_dir = Path(run_dir)
    if rims not in RIMS:
        raise ValueError(f"rims: expected one of {', '.join(RIMS)}, got {rims!r}")
    if not min_diameter_px >= 0:
        raise ValueError(f"min_diameter_px: expected a number >= 0, got {min_diameter_px!r}")
    frames = frame_jsons(run_dir)
    if not frames:
        raise ValueError(f"{run_dir}: expected frames/NNNNNN.json (a run, render or dataset folder), found none")
    images, annotations = [], []
    for frame_json in frames:
        meta = read_frame_json(frame_json)
        image = frame_json.parent / meta["image"]
        width, height = png_header(image)[:2]
        image_id = int(frame_json.stem)
        # relpath, not relative_to: an image named by an absolute or ../ path is relative to run_dir too.
        images.append({"id": image_id, "file_name": os.path.relpath(image, run_dir), "width": width,
                       "height": height, "sun_azimuth_deg": meta.get("sun_azimuth_deg"),
                       "sun_elevation_deg": meta.get("sun_elevation_deg")})
        for crater_id, ellipse, surviving in _rims(frame_json, meta, rims):
            if 2.0 * ellipse[2] < min_diameter_px:
                continue
            # COCO's coordinates put (0, 0) at the top-left pixel's corner, CONTRACT.md's at its centre.
            centre, half = np.array(ellipse[:2]) + 0.5, _half_extents(ellipse)
            lo, hi = centre - half, centre + half
            poly = ellipse_polygon(ellipse) + 0.5
            if np.any(lo < 0) or np.any(hi > [width, height]):
                # A rim cut by the border: its part in the image, and the box of that part.
                poly = clip_polygon(poly, width, height)
                if len(poly) < 3:
                    continue
                part = clip_polygon(ellipse_polygon(ellipse, BOX_VERTICES) + 0.5, width, height)
                lo, hi = part.min(axis=0), part.max(axis=0)
            # The polygon's area (shoelace): a rim cut by the border covers only its part in the image.
            area = 0.5 * abs(float(poly[:, 0] @ np.roll(poly[:, 1], 1) - poly[:, 1] @ np.roll(poly[:, 0], 1)))
            annotations.append({"id": len(annotations) + 1, "image_id": image_id, "category_id": 1,
                                "bbox": [*lo, *(hi - lo)], "area": area, "iscrowd": 0,
                                "segmentation": [poly.ravel().tolist()], "ellipse": ellipse,
                                "crater_id": crater_id, "surviving": surviving})
    coco = {"info": {"description": f"craternav {rims} rims of {run_dir}", "rims": rims,
                     "min_diameter_px": min_diameter_px},
            "images": images, "annotations": annotations,
            "categories": [{"id": 1, "name": "crater", "supercategory": "landform"}]}
    path = write_json(Path(out) if out is not None else run_dir / "coco.json", coco)
    return path, len(images), len(annotations)
