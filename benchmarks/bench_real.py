"""Crater detection on a real, hand-labelled Mars image: precision, recall and F1 (issue 5).

The image and its labels are PyCDA's holdout tile (Klear et al., PyCDA, MIT licence): a 1700 x 1700 px
8-bit tile of Mars imagery with 409 craters labelled by hand (centre and diameter, px). They ship
inside PyCDA's source distribution, which is fetched once from the Python registry with
``pip download pycda==0.1.16`` into ``out/data/`` (nothing is installed); without the registry this
benchmark says so and stops.

Scoring follows PyCDA's rule (``pycda.error_stats``): a detection matches a labelled crater when the
distance between (x, y, D) and (x', y', D') is at most 0.4 D', one to one (here greedily, nearest pairs first). Recall
is over the labelled craters with D >= the size cut; a detection is a false positive when it matches
no labelled crater (of any size) and its D is at least the cut. Both sun-azimuth modes are scored:
estimated from the image (what a user pointing the detector at a new frame gets) and the best fixed
azimuth found by scanning (an upper bound on what knowing the Sun would give). The seed's Edge
Drawing detector is the baseline. Figure to compare with (DOMAIN.md): open CNN detectors, F1 about
0.6-0.7 for D >= 10 px and 0.77 for D >= 20 px on this kind of imagery; Edge Drawing alone 0.06.

The candidate budget is the whole image's and acts as a rank threshold as well: a line scores the shipped
detector with budgets from 300 to a frame's density for this tile's area (``DetectorParams.max_candidates``).

The detector's rims here come out larger than the hand labels: it reports rim crests, the labels follow the
steepest shading of the inner walls (docs/detection_status.md). A line scores the detections moved to their walls
(``nav.adapt.wall_rims``, which uses no label), also searched from 12 px (the walls of a 16 px crest lie at about
13 px, and the score counts labels from 10 px), and another calibrates the size on labels, two-fold: the factor
(``nav.adapt.rim_scale_from_labels``) is measured on one half of the tile (x below or above its middle) and
applied (``rescale_rims``) to the detections of the other half, which are scored against that half's labels;
the two halves' counts are pooled. No label is used to score the detections it calibrated.

The verifier learned from rendered frames, and separates real craters from clutter less well. The last line
adapts it to the imagery, two-fold in the same way (``nav.adapt.adapt_verifier`` on one half, which also
measures the rim scale; the other half scored), and searches down to 12 px (:data:`ADAPTED`): what a user with
one labelled image of a new kind of imagery gets. CNN detectors learn from such labels too.

It also draws the tile's top-left quarter with the labels and the detections as shipped, coloured by that
matching, into ``out/bench/real_mars_tile.jpg``, and precision against recall by ``min_score`` (as shipped and with
the rims at the walls from 12 px; the adapted verifier's points) into ``out/bench/real_mars_pr.png`` (README's
figures).

Run: .venv/bin/python benchmarks/bench_real.py
"""

from __future__ import annotations

import subprocess
import sys
import tarfile
import time
import warnings
from pathlib import Path

import numpy as np

from craternav.nav.adapt import adapt_verifier, rescale_rims, rim_scale_from_labels, wall_rims
from craternav.nav.detect import DetectorParams, detect_craters, frame_density_budget
from craternav.nav.imageio import read_image
from bench_detect import BENCH_OUT, PR_MIN_SCORES, write_pr_figure

DATA = Path(__file__).resolve().parents[1] / "out" / "data"
SDIST = "pycda-0.1.16.tar.gz"
MEMBERS = {"image": "pycda-0.1.16/pycda/sample_imgs/holdout_tile.pgm",
           "labels": "pycda-0.1.16/pycda/sample_imgs/holdout_tile_labels.csv"}
MATCH_FRACTION = 0.4
SIZE_CUTS_PX = (10.0, 20.0)
#: The adapted detector's parameters: rims from 12 px (the 10 px labels' rims reach about 12 px in the detector's
#: convention), candidates enough for a 1700^2 tile, and the adapted probability's even odds.
ADAPTED = DetectorParams(min_diameter_px=12.0, max_candidates=3000, min_score=0.5)


def fetch() -> dict[str, Path] | None:
    """Paths of the tile and its labels, downloading PyCDA's sdist once; None without the registry."""
    paths = {k: DATA / Path(m).name for k, m in MEMBERS.items()}
    if all(p.exists() for p in paths.values()):
        return paths
    DATA.mkdir(parents=True, exist_ok=True)
    sdist = DATA / SDIST
    if not sdist.exists():
        cmd = [sys.executable, "-m", "pip", "download", "pycda==0.1.16", "--no-deps", "--no-binary", ":all:",
               "-q", "-d", str(DATA)]
        if subprocess.run(cmd, capture_output=True).returncode != 0 or not sdist.exists():
            return None
    with tarfile.open(sdist) as tar:
        for key, member in MEMBERS.items():
            data = tar.extractfile(member).read()
            tmp = paths[key].with_suffix(paths[key].suffix + ".part")
            tmp.write_bytes(data)
            tmp.replace(paths[key])
    return paths


def match(pred: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PyCDA's one-to-one matching of (x, y, D) rows: (pred matched?, truth matched?), nearest pairs first."""
    d = np.linalg.norm(pred[None, :, :] - truth[:, None, :], axis=2) / truth[:, 2:3]
    ti, pi = np.nonzero(d <= MATCH_FRACTION)
    order = np.argsort(d[ti, pi], kind="stable")
    pm, tm = np.zeros(len(pred), bool), np.zeros(len(truth), bool)
    for t, p in zip(ti[order], pi[order]):
        if not (tm[t] or pm[p]):
            tm[t] = pm[p] = True
    return pm, tm


def counts(pred: np.ndarray, truth: np.ndarray, cut: float) -> np.ndarray:
    """(true positives, false negatives, false positives) for craters of diameter >= ``cut`` px."""
    pm, tm = match(pred, truth)
    big = truth[:, 2] >= cut
    return np.array([tm[big].sum(), (~tm[big]).sum(), (~pm & (pred[:, 2] >= cut)).sum()])


def prf(tp: int, fn: int, fp: int) -> tuple[float, float, float]:
    """(precision, recall, F1) of counts."""
    p, r = tp / max(tp + fp, 1), tp / max(tp + fn, 1)
    return p, r, 2 * p * r / max(p + r, 1e-12)


def scores(pred: np.ndarray, truth: np.ndarray, cut: float) -> tuple[float, float, float]:
    """(precision, recall, F1) for craters of diameter >= ``cut`` px (module docstring)."""
    return prf(*counts(pred, truth, cut))


def as_xyd(det) -> np.ndarray:
    """Detections as (x, y, D) rows, D the mean of the two axes."""
    e = det.ellipses
    return np.c_[e[:, 0], e[:, 1], e[:, 2] + e[:, 3]] if len(e) else np.zeros((0, 3))


def main():
    paths = fetch()
    if paths is None:
        print("real Mars tile: PyCDA's sdist could not be fetched from the Python registry; nothing measured")
        return
    image = read_image(paths["image"])
    # The tile is 2.8 frames' area: detect_craters warns that the shipped budget is below a frame's density,
    # which the budget sweep below measures.
    warnings.filterwarnings("ignore", message="detect_craters: max_candidates", category=RuntimeWarning)
    # PyCDA's columns are named long, lat: image column (x) and row (y), in pixels.
    truth = np.loadtxt(paths["labels"], delimiter=",", skiprows=1)
    print(f"real Mars tile (PyCDA holdout, {image.shape[1]} x {image.shape[0]} px, {len(truth)} labelled craters, "
          f"{int((truth[:, 2] >= 10).sum())} of D >= 10 px, {int((truth[:, 2] >= 20).sum())} of D >= 20 px)")
    t = time.perf_counter()
    estimated = detect_craters(image)
    ms = 1000 * (time.perf_counter() - t)
    runs = {f"illumination, sun estimated ({estimated.sun_azimuth_image_deg:.0f} deg), {ms:.0f} ms": estimated}
    scan = {az: detect_craters(image, float(az)) for az in range(0, 360, 30)}
    best = max(scan, key=lambda az: scores(as_xyd(scan[az]), truth, SIZE_CUTS_PX[0])[2])
    runs[f"illumination, best fixed azimuth of 12 ({best} deg)"] = scan[best]
    runs["illumination, sun estimated, rims at the walls (wall_rims)"] = wall_rims(image, estimated)
    from12 = detect_craters(image, min_diameter_px=12.0)
    runs["the same, searched from 12 px"] = wall_rims(image, from12)
    runs["edge_drawing (the seed's baseline)"] = detect_craters(image, method="edge_drawing")
    for name, det in runs.items():
        cells = []
        for cut in SIZE_CUTS_PX:
            p, r, f1 = scores(as_xyd(det), truth, cut)
            cells.append(f"D >= {cut:.0f} px: P {p:.3f} R {r:.3f} F1 {f1:.3f}")
        print(f"  {name:<58s} {len(det):4d} det   " + "   ".join(cells))
    print(f"  {write_figure(image, truth, estimated)}: the tile's top-left quarter, labels of D >= "
          f"{SIZE_CUTS_PX[0]:.0f} px green, the detections as shipped blue where they match one and red where not")
    # The candidate budget is the whole image's and acts as a rank threshold (DetectorParams.max_candidates).
    density = frame_density_budget(image.shape)
    sweep = {n: scores(as_xyd(detect_craters(image, estimated.sun_azimuth_image_deg, max_candidates=n)), truth,
                       SIZE_CUTS_PX[0])[2] for n in (300, 450, DetectorParams.max_candidates, 900, 1200, density)}
    names = {n: f"{n} (a frame's density)" if n == density else str(n) for n in sweep}
    print(f"  ... F1 (D >= {SIZE_CUTS_PX[0]:.0f} px) by candidate budget, sun as estimated: "
          + ", ".join(f"{names[n]}: {f1:.3f}" for n, f1 in sweep.items()))
    # Two-fold size calibration (module docstring): scale from one half, scored on the other.
    middle = image.shape[1] // 2
    side_t, side_d = truth[:, 0] >= middle, estimated.ellipses[:, 0] >= middle
    pooled = {cut: np.zeros(3, int) for cut in SIZE_CUTS_PX}
    factors = []
    for half in (False, True):
        scale = rim_scale_from_labels(estimated.subset(side_d != half), truth[side_t != half, :2],
                                      truth[side_t != half, 2])
        factors.append(scale)
        test = as_xyd(rescale_rims(estimated.subset(side_d == half), scale))
        for cut in SIZE_CUTS_PX:
            pooled[cut] += counts(test, truth[side_t == half], cut)
    _print_pooled(f"... rim size calibrated two-fold (x {factors[0]:.2f} / x {factors[1]:.2f})", pooled,
                  len(estimated))
    # Two-fold adaptation of the verifier (module docstring): adapted on one half's crop, scored on the other.
    pooled = {cut: np.zeros(3, int) for cut in SIZE_CUTS_PX}
    found, ms = 0, []
    for x0, x1 in ((0, middle), (middle, image.shape[1])):
        own = (truth[:, 0] >= x0) & (truth[:, 0] < x1)
        model = adapt_verifier(image[:, x0:x1], truth[own, :2] - [x0, 0], truth[own, 2], estimated.sun_azimuth_image_deg,
                               params=ADAPTED)
        t = time.perf_counter()
        det = detect_craters(image, estimated.sun_azimuth_image_deg, params=ADAPTED, verifier=model)
        ms.append(1000 * (time.perf_counter() - t))
        other = det.subset((det.ellipses[:, 0] < x0) | (det.ellipses[:, 0] >= x1))
        found += len(other)
        for cut in SIZE_CUTS_PX:
            pooled[cut] += counts(as_xyd(other), truth[~own], cut)
    _print_pooled(f"... verifier adapted two-fold, from 12 px ({np.mean(ms):.0f} ms)", pooled, found)
    # Precision and recall by min_score, from one search at the lowest (bench_detect.frame_pr_curve says why).
    low = {"as shipped": detect_craters(image, estimated.sun_azimuth_image_deg, min_score=PR_MIN_SCORES[0]),
           "rims at the walls, from 12 px": wall_rims(image, detect_craters(
               image, from12.sun_azimuth_image_deg, min_diameter_px=12.0, min_score=PR_MIN_SCORES[0]))}
    curves = {}
    for name, det in low.items():
        for cut in SIZE_CUTS_PX:
            pr = np.array([scores(as_xyd(det.subset(det.score >= t)), truth, cut)[:2] for t in PR_MIN_SCORES])
            curves[f"{name}, D >= {cut:.0f} px"] = (pr[:, 1], pr[:, 0])
    adapted = {f"adapted two-fold, D >= {cut:.0f} px": prf(*pooled[cut])[1::-1] for cut in SIZE_CUTS_PX}
    path = write_pr_figure(BENCH_OUT / "real_mars_pr.png", "real Mars tile (PyCDA's labels)", curves,
                           f1_levels=(0.7, 0.77), marks=adapted)
    for name, (recall, precision) in curves.items():
        f1 = 2 * recall * precision / np.maximum(recall + precision, 1e-12)
        print(f"  ... F1 by min_score, {name}: " + ", ".join(f"{t}: {v:.3f}" for t, v in zip(PR_MIN_SCORES, f1)))
    print(f"  ... precision against recall: {path}")
    print("  target (issue 5): F1 about 0.7 for D >= 10 px, as open CNN detectors (DOMAIN.md: 0.6-0.7; 0.77 for D >= 20)")


def write_figure(image: np.ndarray, truth: np.ndarray, det) -> Path:
    """``out/bench/real_mars_tile.jpg``: the tile's top-left quarter with the labels of D >= the smaller size cut
    and the detections ``det``, coloured by PyCDA's matching (:func:`match`); returns its path."""
    import cv2

    # The colours and drawing of a run's report, which README shows too.
    from craternav.scenes.report import OVERLAY_COLOURS, draw_ellipses

    matched_det, _ = match(as_xyd(det), truth)
    rgb = cv2.cvtColor(np.clip(image, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    labels = truth[truth[:, 2] >= SIZE_CUTS_PX[0]]
    circles = np.column_stack([labels[:, :2], labels[:, 2:3] / 2, labels[:, 2:3] / 2, np.zeros(len(labels))])
    draw_ellipses(rgb, circles, OVERLAY_COLOURS["frame truth"])
    for ok in (True, False):
        draw_ellipses(rgb, det.ellipses[matched_det == ok],
                      OVERLAY_COLOURS["detection on a drawn rim" if ok else "detection on none"])
    h, w = image.shape
    path = DATA.parent / "bench" / "real_mars_tile.jpg"
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), rgb[: h // 2, : w // 2], [cv2.IMWRITE_JPEG_QUALITY, 88])
    return path


def _print_pooled(name: str, pooled: dict, n_det: int) -> None:
    cells = [f"D >= {cut:.0f} px: P {p:.3f} R {r:.3f} F1 {f1:.3f}"
             for cut in SIZE_CUTS_PX for p, r, f1 in [prf(*pooled[cut])]]
    print(f"  {name:<58s} {n_det:4d} det   " + "   ".join(cells))


if __name__ == "__main__":
    main()
