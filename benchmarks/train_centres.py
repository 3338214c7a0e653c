"""Train the detector's learned centre model (nav/detect_centres.npz) on rendered frames.

Every frame of the runs, and of 48 synthetic frames (``train_detect.synthetic_training_frames``, as the verifier's,
without their opposite-sun copies; one more run below), is searched by the shipped detector without the model
(``learned_centres=False``). Each detection that matches a crater of the frame truth
(``scenes.pipeline.match_ellipses``) gives one sample: its inputs (``nav.centres.centre_inputs``) and the offset of
the crater's centre from its own in the rim's frame, samples of more than :data:`MAX_OFFSET` left out as
mismatches. Each sample is used twice, as it is and mirrored about the sun axis (a bowl lit from one side is as
likely either way across the sun), weighted by its semi-major axis (the scored centre errors are in pixels). The
ridge penalty, and the largest rim the model is applied to (a percentile of the training rims' semi-major axes: the
largest rims are few, and there the model may know less than the detector), are chosen by leave-one-run-out
cross-validation: the pooled centre RMS (px) of the runs left out, over their detections of 20 px and more, is
printed for each. The model is then fitted on every run and written atomically.

Usage (training frames are never the ones reported on)::

    python benchmarks/train_centres.py RUN [RUN ...] [--synthetic 48] [--out nav/detect_centres.npz]

The shipped model was trained on the verifier's eighteen runs (``benchmarks/train_detect.py`` names them). It was
scored on other runs (seeds 7373 and 8484, and the default scene: ``benchmarks/bench_detect.py``).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm import tqdm

from craternav.nav.centres import CENTRE_REACH, CENTRE_SCALARS_MIRRORED, CentreInputs, centre_inputs, centre_shifts
from craternav.nav.detect import detect_craters
from craternav.nav.verifier import CENTRE_MODEL_PATH, CentreModel, fit_centre_model, save_centre_model
from craternav.scenes.pipeline import match_ellipses
from train_detect import rendered_frames, synthetic_training_frames

#: Samples whose crater lies further than this from the detection, in the rim frame's units, are left out.
MAX_OFFSET = 0.3
#: Detections below this diameter (px) are left out: the targets score rims of 20 px and more.
TRAIN_MIN_DIAMETER_PX = 16.0
PENALTIES = (1.0, 3.0, 10.0)
#: Percentiles of the training rims' semi-major axes tried as the largest rim the model is applied to.
AXIS_PERCENTILES = (99.0, 99.5, 99.9, 100.0)
#: The cross-validation scores detections of this diameter (px) and more, as the targets.
SCORED_DIAMETER_PX = 20.0


class Samples(NamedTuple):
    """One run's training samples, and each detection's frame for scoring."""

    patches: np.ndarray
    scalars: np.ndarray
    targets: np.ndarray  # (N, 2): the crater's centre offset in the rim's frame
    frames: np.ndarray  # (N, 2, 2)
    axes: np.ndarray  # (N,): semi-major axes (px)


def samples(frames, name: str) -> Samples:
    """The training samples of ``frames``, (image, image sun azimuth, rims) each."""
    parts = []
    for image, az, rims in tqdm(list(frames), desc=f"detect {name}", unit="frame"):
        det = detect_craters(image, az, learned_centres=False)
        det = det.subset(2 * det.ellipses[:, 2] >= TRAIN_MIN_DIAMETER_PX)
        it, jf = match_ellipses(rims, det.ellipses)
        det = det.subset(jf)
        inputs = centre_inputs(image, det)
        t = np.linalg.solve(inputs.frames, (rims[it, :2] - det.ellipses[:, :2])[..., None])[..., 0]
        keep = np.hypot(t[:, 0], t[:, 1]) <= MAX_OFFSET
        parts.append(Samples(inputs.patches[keep], inputs.scalars[keep], t[keep], inputs.frames[keep],
                             det.ellipses[keep, 2]))
    return Samples(*(np.concatenate(arrays) for arrays in zip(*parts)))


def run_samples(run) -> Samples:
    """The training samples of every frame of a rendered run, against its frame truth."""
    return samples(((fr.image, fr.sun_azimuth_image_deg, fr.truth) for fr in rendered_frames(run)), Path(run).name)


def fitted(runs: list[Samples], l2: float) -> CentreModel:
    """The model fitted on ``runs``, each sample also mirrored about the sun axis, applied up to their largest rim."""
    s = Samples(*(np.concatenate(arrays) for arrays in zip(*runs)))
    patches = np.concatenate([s.patches, s.patches[:, :, ::-1]])
    scalars = np.concatenate([s.scalars, s.scalars * CENTRE_SCALARS_MIRRORED])
    targets = np.concatenate([s.targets, s.targets * [1.0, -1.0]])
    return fit_centre_model(patches, scalars, targets, np.tile(s.axes, 2), reach=CENTRE_REACH,
                            max_axis_px=float(s.axes.max()), l2=l2)


def up_to(model: CentreModel, runs: list[Samples], axis_percentile: float) -> CentreModel:
    """``model`` applied up to the semi-major axis at ``axis_percentile`` of those of ``runs``."""
    return replace(model, max_axis_px=float(np.percentile(np.concatenate([r.axes for r in runs]), axis_percentile)))


def rms_px(s: Samples, model: CentreModel | None) -> float:
    """Centre RMS (px) of the samples' detections of :data:`SCORED_DIAMETER_PX` and more, moved by ``model`` where
    it applies, as the detector moves them (``nav.centres.centre_shifts``)."""
    s = Samples(*(array[2 * s.axes >= SCORED_DIAMETER_PX] for array in s))
    err = np.einsum("nij,nj->ni", s.frames, s.targets)
    if model is not None:
        use = s.axes <= model.max_axis_px
        err[use] -= centre_shifts(model, CentreInputs(s.patches[use], s.scalars[use], s.frames[use]))
    return float(np.sqrt(np.mean(np.sum(err * err, axis=1))))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="rendered run folders (frames/*.json)")
    ap.add_argument("--synthetic", type=int, default=48, help="synthetic frames added to the training set, as one "
                    "more run")
    ap.add_argument("--out", default=str(CENTRE_MODEL_PATH))
    args = ap.parse_args(argv)
    if len(args.runs) < 2:
        ap.error("expected at least two runs (the penalty is chosen by leaving one out)")
    runs = [run_samples(r) for r in args.runs]
    if args.synthetic:
        runs.append(samples(((image, az, rims) for _, image, az, rims in synthetic_training_frames(args.synthetic)),
                            "synthetic"))
    n = [int(np.sum(2 * r.axes >= SCORED_DIAMETER_PX)) for r in runs]

    def pooled(rms):
        return float(np.sqrt(np.dot(n, np.square(rms)) / sum(n)))

    print(f"centre RMS (px) of the runs left out (D >= {SCORED_DIAMETER_PX:.0f} px), pooled; the detector's own "
          f"{pooled([rms_px(r, None) for r in runs]):.3f}:")
    scores = {}
    for l2 in PENALTIES:
        rms = np.zeros((len(runs), len(AXIS_PERCENTILES)))
        for k, r in enumerate(tqdm(runs, desc=f"l2 {l2:g}, each run left out", unit="run", leave=False)):
            others = runs[:k] + runs[k + 1:]
            model = fitted(others, l2)
            rms[k] = [rms_px(r, up_to(model, others, q)) for q in AXIS_PERCENTILES]
        scores.update({(l2, q): pooled(rms[:, i]) for i, q in enumerate(AXIS_PERCENTILES)})
        print(f"  l2 {l2:g}: "
              + ", ".join(f"{scores[l2, q]:.4f} up to the {q:g}th percentile" for q in AXIS_PERCENTILES))
    l2, q = min(scores, key=scores.get)
    model = up_to(fitted(runs, l2), runs, q)
    save_centre_model(args.out, model)
    print(f"{sum(len(r.axes) for r in runs)} matched detections from {len(runs)} runs, l2 {l2:g}, applied up to a = "
          f"{model.max_axis_px:.0f} px (the {q:g}th percentile) -> {args.out}")


if __name__ == "__main__":
    main()
