"""Train the crater detector's verifier (nav/detect_verifier.npz) on rendered and synthetic frames.

Every rim candidate the illumination detector fits (``nav.detect.candidate_ellipses``, sun azimuth
known) is labelled a crater when it matches, by the scenes room's rule (centre within 0.25 a, >= 2 px;
semi-major axis within a factor 1.4), the projection of a crater whose rim is on the terrain: in a
rendered run every crater of ``terrain/craters_all.csv`` that is neither destroyed nor erased (also the
ones the catalogue leaves out as obscured: their rims are drawn), in a synthetic frame every drawn rim. Each
synthetic frame is searched once more under the opposite sun, where every candidate is a negative.
First the rim-size correction (from each candidate's nearest concentric rim) and the centre's shift along
the sun (from its match) are fitted, then the quadratic logistic verifier (nav.verifier) to the labels of
the corrected rims and the centre variance to their remaining errors; the model is written atomically.

Usage (training frames are never the ones reported on)::

    craternav dataset SCENE.toml --out /tmp/train --frames 24
    python benchmarks/train_detect.py /tmp/train [/tmp/train2 ...] [--synthetic 48] [--obscured-weight 1]
        [--out nav/detect_verifier.npz]

The shipped model was trained with the defaults on eighteen runs of 24 frames (528 frames with the 48 synthetic ones
and their opposite-sun copies), each a copy of scenes/dataset.toml:

- ``seed`` 1212, 2323, 3434, 4141, 4545, 5151, 5252, 5656, 6262, 6767, 9191 and 9292 with
  ``altitude_range_m = [1700, 2300]`` and sun ``elevation_deg = [12, 65]``,
- 3131, 3232, 7878 and 8989 with ``[900, 1500]`` (larger rims) and ``[12, 65]``,
- 1414 and 2525 with ``[1700, 2300]`` and ``[3, 15]`` (low suns, whose shadows fill the bowls).

The centre model (``benchmarks/train_centres.py``) learned from the same runs. The verifier was scored on other runs
(seeds 5757, 6868, 7373 and 8484, and the default scene).
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from craternav.nav.conics import project_crater_ellipses
from craternav.nav.detect import (FEATURE_NAMES, DetectorParams, candidate_ellipses, corrected_rims,
                                  image_sun_azimuth_deg)
from craternav.nav.imageio import read_image
from craternav.nav.synthetic import synthetic_frame
from craternav.nav.verifier import (MODEL_PATH, Verifier, fit_log_variance, fit_logistic, fit_ridge, quadratic_terms,
                                    save_verifier, standardisation)
from craternav.scenes.pipeline import match_gate

# Candidates below this diameter (px) are left out: the targets score rims of 20 px and more.
TRAIN_MIN_DIAMETER_PX = 16.0

# The weight, in the verifier's fit, of a crater candidate on no rim but ones the catalogue flags obscured (the DEM's
# rim or depth disagrees with it): such rims count to precision but not to recall or identification. Weighed 0.1,
# the default frames gain 0.004 of precision at the same recall, but the threshold that keeps recall (0.36) costs the
# synthetic frames precision, so the shipped model weighs them fully (docs/detection_status.md, "Obscured rims
# weighed less").
OBSCURED_WEIGHT = 1.0


class RenderedFrame(NamedTuple):
    """One frame of a rendered run, with its rims in pixels (rows of ``x, y, a, b, theta``)."""

    name: str
    image: np.ndarray
    sun_azimuth_image_deg: float
    truth: np.ndarray  # the frame JSON's craters: surviving rims
    drawn: np.ndarray  # every rim on the terrain (not destroyed or erased), also those the catalogue leaves out
    drawn_obscured: np.ndarray  # per drawn rim: flagged obscured (the DEM's rim or depth disagrees with the catalogue)
    destroyed: np.ndarray  # the rims of destroyed or erased craters


def rendered_frames(run_dir):
    """Yield a :class:`RenderedFrame` per frame of a run; without ``terrain/craters_all.csv`` the drawn rims are
    the frame truth and there are no destroyed ones."""
    run_dir = Path(run_dir)
    rims = None
    cat = run_dir / "terrain" / "craters_all.csv"
    if cat.exists():
        with open(cat, newline="") as fh:
            rows = list(csv.DictReader(fh))
        rims = tuple(np.array([[float(r[k]) for k in keys] for r in rows]).reshape(-1, len(keys))
                     for keys in (("x", "y", "z"), ("nx", "ny", "nz"), ("diameter",)))
        flag = {k: np.array([r.get(k, "0") != "0" for r in rows], bool) for k in ("destroyed", "erased", "obscured")}
        live = ~flag["destroyed"] & ~flag["erased"]
    for jf in sorted(glob.glob(str(run_dir / "frames" / "*.json"))):
        meta = json.loads(Path(jf).read_text())
        K, R, t = (np.array(meta[k], dtype=float) for k in ("K", "R_cw", "t_cw"))
        truth = np.array([c["ellipse"] for c in meta["craters"]], dtype=float).reshape(-1, 5)
        az = image_sun_azimuth_deg(meta["sun_direction_w"], K, R, t, -R.T @ t * [1, 1, 0])
        drawn, obscured, destroyed = truth, np.zeros(len(truth), bool), np.zeros((0, 5))
        if rims is not None:
            E, ok = project_crater_ellipses(rims[0], rims[1], rims[2][:, 0] / 2, K, R, t)
            drawn, obscured, destroyed = E[ok & live], flag["obscured"][ok & live], E[ok & ~live]
        yield RenderedFrame(Path(jf).stem, read_image(Path(jf).parent / meta["image"]), az, truth, drawn, obscured,
                            destroyed)


def size_targets(found: np.ndarray, rims: np.ndarray) -> np.ndarray:
    """``log(a_rim / a_found)`` of the concentric rim (centre within 0.2 a_rim) whose size is closest,
    among rims from 0.8 to 2.5 times the found one; NaN where there is none."""
    out = np.full(len(found), np.nan)
    if len(found) == 0 or len(rims) == 0:
        return out
    d = np.hypot(found[:, None, 0] - rims[None, :, 0], found[:, None, 1] - rims[None, :, 1])
    lr = np.log(rims[None, :, 2] / found[:, None, 2])
    ok = (d <= np.maximum(0.2 * rims[None, :, 2], 2.0)) & (lr > np.log(0.8)) & (lr < np.log(2.5))
    cost = np.where(ok, np.abs(lr) + d / rims[None, :, 2], np.inf)
    j = np.argmin(cost, axis=1)
    has = np.isfinite(cost[np.arange(len(found)), j])
    out[has] = lr[np.arange(len(found)), j][has]
    return out


def synthetic_training_frames(n: int, seed: int = 900, opposite_sun: bool = False):
    """Synthetic frames of varied sun, tilt and size (nav.synthetic), as (name, image, azimuth, rims).

    With ``opposite_sun`` each comes once more under the opposite sun, without rims: there the craters are hills,
    not bowls, and every candidate is a negative. Without them the verifier never sees a wrong sun, and one
    trained on sixteen rendered runs passed rims beside most craters under it, shifted along the sun by three
    quarters of the crater's radius (``tests/test_detect.py``, the wrong sun side).
    """
    rng = np.random.default_rng(seed)
    specs = [dict(sun_elevation_deg=float(rng.uniform(12, 65)), sun_azimuth_deg=float(rng.uniform(0, 360)),
                  tilt_deg=float(rng.uniform(0, 25)), noise=float(rng.uniform(0.005, 0.03)), seed=seed + k)
             for k in range(n)]
    seen = []  # kept for the opposite-sun pass: a frame takes a second to draw
    for k, spec in enumerate(specs):
        fr = synthetic_frame(768, n_craters=60, diameter_px=(14, 160), **spec)
        if opposite_sun:
            seen.append((fr.image, fr.sun_azimuth_image_deg))
        yield f"synthetic{k}", fr.image, fr.sun_azimuth_image_deg, fr.ellipses
    # After all the others, so that the even and the odd frames (main's validation split) get half of them each.
    for k, (image, az) in enumerate(seen):
        yield f"synthetic{k}-opposite-sun", image, az + 180.0, np.zeros((0, 5))


def collect(runs, n_synthetic: int, params: DetectorParams | None = None):
    """Per training frame: the fitted candidate ellipses, their features, the frame's drawn rims and those of them
    not flagged obscured, its image sun azimuth (deg) and its weight in the fits.

    The synthetic frames (with their opposite-sun copies) weigh as much together as the rendered ones: with many
    rendered runs they would otherwise be outnumbered, and the verifier would pass flatter false rims on the sharp
    bowls of synthetic and real images.
    """
    es, xs, rims, clear, azs = [], [], [], [], []
    sources = [(f.name, f.image, f.sun_azimuth_image_deg, f.drawn, f.drawn[~f.drawn_obscured])
               for run in runs for f in rendered_frames(run)]
    n_rendered = len(sources)
    sources += [(name, img, az, drawn, drawn)
                for name, img, az, drawn in synthetic_training_frames(n_synthetic, opposite_sun=True)]
    n_synthetic_frames = len(sources) - n_rendered
    share = n_rendered / n_synthetic_frames if n_rendered and n_synthetic_frames else 1.0
    weights = [1.0] * n_rendered + [share] * n_synthetic_frames

    for name, img, az, drawn, unobscured in sources:
        e, _, f = candidate_ellipses(img, az, params)
        # The many small candidates (mostly true) would dominate the fit where it is never scored.
        keep = 2 * e[:, 2] >= TRAIN_MIN_DIAMETER_PX
        es.append(e[keep])
        xs.append(f[keep])
        rims.append(drawn)
        clear.append(unobscured)
        azs.append(az)
        print(f"  {name}: {int(keep.sum())} candidates", flush=True)
    return es, xs, rims, clear, azs, weights


def labels(model: Verifier, es, xs, rims, azs) -> np.ndarray:
    """1 where a candidate, corrected by ``model``, matches a drawn rim."""
    out = []
    for e, f, r, az in zip(es, xs, rims, azs):
        out.append(match_gate(corrected(model, e, f, az), r).any(axis=1))
    return np.concatenate(out).astype(float)


def corrected(model: Verifier, e: np.ndarray, f: np.ndarray, az: float) -> np.ndarray:
    """The candidates' rims after ``model``'s size correction and centre shift (nav.detect.corrected_rims)."""
    return corrected_rims(e, np.zeros_like(e), f, az, model)[0]


def nearest_matches(model: Verifier, es, xs, rims, azs):
    """Per candidate: the centre error ``c_rim - c`` (px) of its corrected rim to the nearest drawn rim that
    it matches, NaN where it matches none."""
    out = []
    for e, f, r, az in zip(es, xs, rims, azs):
        err = np.full((len(e), 2), np.nan)
        if len(r):
            c = corrected(model, e, f, az)
            gate = match_gate(c, r)
            d = r[None, :, :2] - c[:, None, :2]
            j = np.argmin(np.where(gate, np.sum(d * d, axis=2), np.inf), axis=1)
            has = gate.any(axis=1)
            err[has] = d[np.arange(len(e)), j][has]
        out.append(err)
    return np.concatenate(out)


def verifier_weights(weights, on_drawn, on_clear, obscured_weight: float) -> np.ndarray:
    """The candidates' weights in the verifier's fit: ``weights`` times ``obscured_weight`` where a candidate is on a
    drawn rim (``on_drawn``) but on none that is not flagged obscured (``on_clear``)."""
    only_obscured = (np.asarray(on_drawn) == 1) & (np.asarray(on_clear) == 0)
    return np.asarray(weights, dtype=float) * np.where(only_obscured, obscured_weight, 1.0)


def fit(es, xs, rims, clear, azs, l2: float, frame_weights=None,
        obscured_weight: float = OBSCURED_WEIGHT) -> Verifier:
    """The size model from concentric candidates, the centre shift along the sun and the verifier on the
    corrected rims' matches, and the centre variance after the shift; each frame's candidates weighted by its
    ``frame_weights`` entry (default 1). A crater candidate that matches none of its frame's ``clear`` rims (the
    drawn ones not flagged obscured) weighs ``obscured_weight`` times as much in the verifier."""
    x = np.concatenate(xs)
    sw = np.concatenate([np.full(len(e), 1.0 if frame_weights is None else frame_weights[k])
                         for k, e in enumerate(es)])
    mean, scale = standardisation(x)
    zeros = np.zeros(len(quadratic_terms(x[:1])[0]))
    target = np.concatenate([size_targets(e, r) for e, r in zip(es, rims)])
    has = np.isfinite(target)
    size_w, size_sd = fit_ridge(x[has], target[has], mean, scale, l2=l2, sample_weight=sw[has])
    probe = Verifier(mean, scale, zeros, FEATURE_NAMES, size_w, size_sd, zeros, zeros)
    err = nearest_matches(probe, es, xs, rims, azs)
    az = np.radians(np.concatenate([np.full(len(e), a) for e, a in zip(es, azs)]))
    along = (err[:, 0] * np.cos(az) + err[:, 1] * np.sin(az)) / np.concatenate([e[:, 2] for e in es])
    has = np.isfinite(along)
    shift_w, _ = fit_ridge(x[has], along[has], mean, scale, l2=l2, sample_weight=sw[has])
    probe = Verifier(mean, scale, zeros, FEATURE_NAMES, size_w, size_sd, zeros, shift_w)
    y = labels(probe, es, xs, rims, azs)
    lw = verifier_weights(sw, y, labels(probe, es, xs, clear, azs), obscured_weight)
    w = fit_logistic(x, y, mean, scale, l2=l2, sample_weight=lw)
    err = nearest_matches(probe, es, xs, rims, azs)
    has = np.isfinite(err[:, 0])
    centre_w = fit_log_variance(x[has], np.sum(err[has] ** 2, axis=1), mean, scale, l2=l2, sample_weight=sw[has])
    return Verifier(mean, scale, w, FEATURE_NAMES, size_w, size_sd, centre_w, shift_w)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="rendered run folders (frames/*.json, terrain/craters_all.csv)")
    ap.add_argument("--synthetic", type=int, default=48, help="synthetic frames added to the training set")
    ap.add_argument("--l2", type=float, default=3.0, help="ridge penalty of the four regressions")
    ap.add_argument("--obscured-weight", type=float, default=OBSCURED_WEIGHT,
                    help="weight of the crater candidates only on rims flagged obscured, in the verifier's fit")
    ap.add_argument("--out", default=str(MODEL_PATH))
    args = ap.parse_args(argv)
    if not args.obscured_weight > 0:
        ap.error(f"--obscured-weight: expected a positive number, got {args.obscured_weight}")
    es, xs, rims, clear, azs, weights = collect(args.runs, args.synthetic)
    # Frames with an odd index validate the model fitted on the even ones, then all are used.
    probe = fit(es[::2], xs[::2], rims[::2], clear[::2], azs[::2], args.l2, weights[::2], args.obscured_weight)
    p = probe.probability(np.concatenate(xs[1::2]))
    yv = labels(probe, es[1::2], xs[1::2], rims[1::2], azs[1::2])
    for thr in (0.3, 0.5, 0.7):
        tp, fp = np.sum((p >= thr) & (yv == 1)), np.sum((p >= thr) & (yv == 0))
        print(f"validation at p >= {thr}: {tp / max(np.sum(yv == 1), 1):.3f} of true candidates kept, "
              f"precision {tp / max(tp + fp, 1):.3f}")
    model = fit(es, xs, rims, clear, azs, args.l2, weights, args.obscured_weight)
    y = labels(model, es, xs, rims, azs)
    save_verifier(args.out, model)
    print(f"{len(y)} candidates ({int(y.sum())} craters) from {len(es)} frames, rim size residual "
          f"{model.size_sd:.3f} (log) -> {args.out}")

if __name__ == "__main__":
    main()
