"""Crater detection figures beside the issue's targets (issue 5), on synthetic 1024 x 1024 frames.

Frames: nav.synthetic (Lambert-shaded heightfield, cast shadows, pinhole camera, exact rim ellipses),
sun elevations 15-60 deg, azimuths all round, nadir and tilted views. Scored for rims of diameter
>= 20 px (tests/test_detect.py's rule). Also the seed's Edge Drawing baseline, and a real lunar image
(skimage.data.moon(), no labels: only counts and time). Rendered frames, when a run exists
(``CRATERNAV_FRAMES``, folders joined by ``os.pathsep``, or ``out/default``: ``frames/*.json`` +
``terrain/craters_all.csv``), are scored with the scenes room's matching rule against the frame truth,
and their precision also against every drawn rim that is not destroyed or erased (the frame truth leaves
out rims flagged "obscured"); the false rims are counted by what lies under them (:func:`false_rim_causes`) and
looked for on the DEM beside the right detections (:func:`dem_bowls`: does the terrain hold a bowl of their size
there?) and at the crests that the DEM holds about the obscured craters' centres (:func:`obscured_crests`: the
precision that counting those would give, which is not the target's); the centre RMS and the time per frame are
also given without the two refinements of the centres, from the bowl's point symmetry and from the learned centre
model (``DetectorParams.point_symmetry``, ``learned_centres``), and recall and precision by ``min_score`` are
drawn into ``out/bench/detect_pr_rendered.png``.
With ``CRATERNAV_TRAIN_FRAMES`` (rendered runs, never the scored ones) the shipped verifier
nav/detect_verifier.npz is retrained first (benchmarks/train_detect.py).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from craternav.nav.conics import project_crater_ellipses  # noqa: E402
from craternav.nav.detect import detect_craters  # noqa: E402
from craternav.nav.synthetic import synthetic_frame  # noqa: E402
from craternav.nav.verifier import MODEL_PATH, default_verifier  # noqa: E402
from craternav.render.geometry import backproject_depth  # noqa: E402
from craternav.scenes.pipeline import match_ellipses, match_gate  # noqa: E402
from craternav.terrain import read_terrain  # noqa: E402
from craternav.terrain.catalogue import measure_rims, rim_planes  # noqa: E402
from craternav.terrain.generate import prominent  # noqa: E402
from test_detect import score  # noqa: E402
from train_detect import main as train_main, rendered_frames  # noqa: E402

#: Diameter bands (px) of the rendered frames' recall and precision.
BANDS_PX = (20.0, 30.0, 45.0, 70.0, np.inf)
CASES = [(15, 30, 0), (25, 120, 15), (40, 210, 0), (60, 300, 20), (20, 250, 10), (50, 80, 0), (30, 160, 25), (45, 340, 5)]


def _timed(fn, repeats=3):
    fn()
    best = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best.append(time.perf_counter() - t)
    return out, 1000 * float(np.median(best))


def main():
    train = os.environ.get("CRATERNAV_TRAIN_FRAMES")
    if train:
        # Retrain the shipped verifier first (never on the frames reported below).
        train_main([*train.split(os.pathsep), "--out", str(MODEL_PATH)])
        default_verifier.cache_clear()
    rows = {m: {"rec": [], "prec": [], "err": [], "ms": []} for m in ("known sun", "estimated sun", "edge_drawing")}
    az_err = []
    for k, (el, az, tilt) in enumerate(CASES):
        fr = synthetic_frame(1024, n_craters=90, diameter_px=(14, 220), sun_elevation_deg=el, sun_azimuth_deg=az,
                             tilt_deg=tilt, noise=0.015, seed=100 + k)
        runs = {
            "known sun": lambda: detect_craters(fr.image, fr.sun_azimuth_image_deg),
            "estimated sun": lambda: detect_craters(fr.image),
            "edge_drawing": lambda: detect_craters(fr.image, method="edge_drawing"),
        }
        for name, fn in runs.items():
            det, ms = _timed(fn)
            r, p, err = score(det.ellipses, fr.ellipses, 1024)
            rows[name]["rec"].append(r)
            rows[name]["prec"].append(p)
            rows[name]["err"].append(err)
            rows[name]["ms"].append(ms)
            if name == "estimated sun":
                az_err.append((det.sun_azimuth_image_deg - fr.sun_azimuth_image_deg + 180) % 360 - 180)
        print(f"frame {k}: sun el {el:2d} az {az:3d} tilt {tilt:2d}: {len(fr.ellipses)} true rims, "
              + ", ".join(f"{n} R {rows[n]['rec'][-1]:.2f} P {rows[n]['prec'][-1]:.2f}" for n in rows))
    print()
    print(f"{'method':<15} {'recall':>8} {'precision':>10} {'centre RMS px':>14} {'ms/frame':>9}")
    for name, v in rows.items():
        err = np.concatenate(v["err"])
        rms = float(np.sqrt(np.mean(err**2))) if len(err) else float("nan")
        print(f"{name:<15} {np.mean(v['rec']):8.3f} {np.mean(v['prec']):10.3f} {rms:14.3f} {np.median(v['ms']):9.1f}")
    print("targets        recall >= 0.9, precision >= 0.95 (D >= 20 px), centre RMS <= 1 px, <= 200 ms / 1024^2 frame")
    print(f"sun azimuth estimate: max |error| {np.max(np.abs(az_err)):.1f} deg, RMS {np.sqrt(np.mean(np.square(az_err))):.1f} deg")
    try:
        from skimage import data
    except ImportError:
        print("scikit-image not installed: no real-image figure")
    else:
        img = data.moon()
        det, ms = _timed(lambda: detect_craters(img))
        print(f"skimage.data.moon() (512 x 512, real, unlabelled): {len(det)} craters, sun azimuth estimated "
              f"{det.sun_azimuth_image_deg:.0f} deg, {ms:.0f} ms; F1 cannot be measured without labels")
    runs = os.environ.get("CRATERNAV_FRAMES", str(Path(__file__).resolve().parents[1] / "out" / "default"))
    for run in runs.split(os.pathsep):
        rendered(Path(run))


def rendered(run_dir: Path):
    """Score one rendered run (sun azimuth known): recall against the frame truth, precision against
    every drawn rim (not destroyed or erased), centre RMS and the centre sigmas' calibration."""
    frames = list(rendered_frames(run_dir))
    if not frames:
        print(f"no rendered frames under {run_dir} (run `make run` or set CRATERNAV_FRAMES)")
        return
    print(f"rendered frames in {run_dir} (D >= 20 px, sun azimuth known):")
    recs, precs, precs_all, errs, zs, ms, ms_plain, errs_plain = [], [], [], [], [], [], [], []
    # The detections of D >= 20 px by what they matched, and random places of their sizes, as ground circles.
    grounds = {k: [] for k in DEM_CHECK_KINDS}
    rng = np.random.default_rng(0)
    # Counts per diameter band: true rims, those found; detections, those on a drawn rim.
    bands = np.zeros((4, len(BANDS_PX) - 1), int)
    causes = dict.fromkeys(FALSE_RIM_CAUSES, 0)
    curve = np.zeros((len(frames), len(PR_MIN_SCORES), 2))  # per frame and min_score: recall, precision
    tile = read_terrain(run_dir / "terrain") if (run_dir / "terrain" / "dem.tif").is_file() else None
    crests = obscured_crests(tile) if tile is not None else None
    # Per frame, precision with the false rims on an obscured crater's DEM crest counted right; random places on
    # a drawn rim, and on a drawn rim or such a crest.
    precs_crest, false_on_crest, places_on = [], 0, np.zeros(3, int)
    for k, frame in enumerate(frames):
        name, img, az, truth, drawn = frame[:5]
        det, dt = _timed(lambda: detect_craters(img, az), repeats=1)
        curve[k] = frame_pr_curve(detect_craters(img, az, min_score=PR_MIN_SCORES[0]), truth, drawn)
        # What the centres' refinements cost and give, timed beside the rest on the same machine at the same moment.
        plain, dt_plain = _timed(lambda: detect_craters(img, az, point_symmetry=False, learned_centres=False),
                                 repeats=1)
        ms_plain.append(dt_plain)
        ip, jp = match_ellipses(truth, plain.ellipses)
        errs_plain.append(np.hypot(*(plain.ellipses[jp, :2] - truth[ip, :2]).T)[2 * truth[ip, 2] >= 20])
        e = det.ellipses
        it, jf_ = match_ellipses(truth, e)
        big_t, big_f = 2 * truth[:, 2] >= 20, 2 * e[:, 2] >= 20
        mt, mf = np.isin(np.arange(len(truth)), it), np.isin(np.arange(len(e)), jf_)
        recs.append(mt[big_t].mean())
        precs.append(mf[big_f].mean())
        _, ja = match_ellipses(drawn, e)
        on_drawn = np.isin(np.arange(len(e)), ja)
        precs_all.append(on_drawn[big_f].mean())
        for k, v in false_rim_causes(e[big_f & ~on_drawn], frame).items():
            causes[k] += v
        places = e[big_f][rng.integers(0, big_f.sum(), 200)] if big_f.any() else np.zeros((0, 5))
        places[:, :2] = rng.uniform(0, img.shape[::-1], (len(places), 2))
        kinds = (e[big_f & mf], e[big_f & on_drawn & ~mf], e[big_f & ~on_drawn], places)
        meta = json.loads((run_dir / "frames" / f"{name}.json").read_text())
        if crests is not None and big_f.any():
            E = projected_rims(meta, *crests)
            on_crest = match_gate(e[big_f & ~on_drawn], E).any(axis=1)
            precs_crest.append((on_drawn[big_f].sum() + on_crest.sum()) / big_f.sum())
            false_on_crest += int(on_crest.sum())
            place_on_drawn = match_gate(places, drawn).any(axis=1)
            places_on += len(places), place_on_drawn.sum(), (place_on_drawn | match_gate(places, E).any(axis=1)).sum()
        for kind, circles in zip(DEM_CHECK_KINDS, ground_circles(run_dir, meta, kinds)):
            grounds[kind].append(circles)
        for row, d in enumerate((truth[:, 2], truth[mt, 2], e[:, 2], e[on_drawn, 2])):
            bands[row] += np.histogram(2 * d, BANDS_PX)[0]
        sel = big_t[it]
        errs.append(np.column_stack([np.hypot(*(e[jf_, :2] - truth[it, :2]).T), 2 * truth[it, 2]])[sel])
        zs.append(((e[jf_, :2] - truth[it, :2]) / det.sigma[jf_, :2])[sel])
        ms.append(dt)
        print(f"  {name}: recall {recs[-1]:.2f}, precision {precs[-1]:.2f} (against all drawn rims "
              f"{precs_all[-1]:.2f}), {dt:.0f} ms")
    (err, d_err), z = np.concatenate(errs).T, np.concatenate(zs)
    band_of = np.digitize(d_err, BANDS_PX) - 1
    rms = [np.sqrt(np.mean(err[band_of == k] ** 2)) if np.any(band_of == k) else np.nan for k in range(len(BANDS_PX) - 1)]
    print(f"  mean: recall {np.mean(recs):.3f}, precision against the frame truth {np.mean(precs):.3f} (it leaves out "
          f"the rims flagged obscured; against all drawn rims {np.mean(precs_all):.3f}), "
          f"centre RMS {np.sqrt(np.mean(err ** 2)):.3f} px, centre error / sigma RMS {np.sqrt(np.mean(z ** 2)):.2f} "
          f"(1 = calibrated), {np.median(ms):.0f} ms/frame; without the point-symmetry and learned centres: centre "
          f"RMS {np.sqrt(np.mean(np.concatenate(errs_plain) ** 2)):.3f} px, {np.median(ms_plain):.0f} ms/frame")
    print("  by rim diameter (px): " + ", ".join(
        f"{lo:.0f}-{hi:.0f}: recall {t_found / max(t_all, 1):.2f} of {t_all}, precision {d_ok / max(d_all, 1):.2f} of "
        f"{d_all}, centre RMS {r:.2f} px"
        for lo, hi, t_all, t_found, d_all, d_ok, r in zip(BANDS_PX[:-1], BANDS_PX[1:], *bands, rms)).replace("-inf", "+"))
    print(f"  false rims (D >= 20 px, on no drawn rim): {sum(causes.values())}, by what lies under them: "
          + "; ".join(f"{k} {v}" for k, v in causes.items()))
    if tile is not None:
        circles = {k: np.concatenate(v) for k, v in grounds.items()}
        bowls = dem_bowls(tile, circles)
        print("  on the DEM under them (each rim's centre and size carried to the ground by the depth map), a bowl "
              "deeper than twice the relief at its size (terrain's rule for a surviving crater): "
              + "; ".join(f"{k} {f:.2f} (median depth / D {r:.3f})" for k, (f, r) in bowls.items()))
        n_places = max(places_on[0], 1)
        print(f"  not the target's scoring: with an obscured crater's rim also taken where the DEM's crest lies about "
              f"its centre now (measure_rims), {false_on_crest} of the false rims match one: precision "
              f"{np.mean(precs_crest):.3f}; random places of the "
              f"detections' sizes match a drawn rim {places_on[1] / n_places:.3f} of the time, a drawn rim or such a "
              f"crest {places_on[2] / n_places:.3f}")
    recall, precision = curve.mean(axis=0).T
    path = write_pr_figure(BENCH_OUT / "detect_pr_rendered.png", "rendered default frames, rims of D >= 20 px",
                           {"illumination detector": (recall, precision)}, target=(0.9, 0.95))
    print("  recall / precision (against all drawn rims) by min_score: "
          + ", ".join(f"{t}: {r:.3f} / {p:.3f}" for t, r, p in zip(PR_MIN_SCORES, recall, precision))
          + f" (figure: {path})")
    print("  targets: recall >= 0.9, precision >= 0.95 (against all drawn rims), centre RMS <= 1 px, <= 200 ms")


#: The verifier thresholds (``DetectorParams.min_score``) of the precision-recall curves.
PR_MIN_SCORES = (0.3, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.98)
BENCH_OUT = Path(__file__).resolve().parents[1] / "out" / "bench"


def frame_pr_curve(det, truth: np.ndarray, drawn: np.ndarray) -> np.ndarray:
    """Recall (against ``truth``) and precision (against ``drawn``) of the rims of D >= 20 px at each of
    :data:`PR_MIN_SCORES`, shape (len(PR_MIN_SCORES), 2), from detections found with the lowest of them.

    Candidates below ``min_score`` are dropped before the duplicates are suppressed, best score first, so a
    rim below a threshold never suppresses one above it: under a given sun azimuth (an estimated one reads the
    verified rims too), the detections scoring at least ``t`` are those that ``min_score=t`` gives
    (``tests/test_detect.py``)."""
    out = np.zeros((len(PR_MIN_SCORES), 2))
    big_t = 2 * truth[:, 2] >= 20
    for i, t in enumerate(PR_MIN_SCORES):
        e = det.ellipses[det.score >= t]
        big_f = 2 * e[:, 2] >= 20
        found = np.isin(np.arange(len(truth)), match_ellipses(truth, e)[0])
        on_drawn = np.isin(np.arange(len(e)), match_ellipses(drawn, e)[1])
        out[i] = found[big_t].mean() if big_t.any() else np.nan, on_drawn[big_f].mean() if big_f.any() else np.nan
    return out


def write_pr_figure(path: Path, title: str, curves: dict, *, target=None, f1_levels=(), marks=None) -> Path:
    """Precision against recall, one line per ``curves`` entry (label: (recall, precision) at
    :data:`PR_MIN_SCORES`, the shipped 0.7 ringed), with the ``target`` corner (recall, precision) shaded, dashed
    lines of equal F1 at ``f1_levels`` and single points ``marks`` (label: (recall, precision)); returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 4.0))
    shipped = PR_MIN_SCORES.index(0.7)
    for label, (recall, precision) in curves.items():
        line, = ax.plot(recall, precision, "o-", ms=4, label=label)
        ax.plot(recall[shipped], precision[shipped], "o", ms=11, mfc="none", color=line.get_color())
        for t, r, p in zip(PR_MIN_SCORES, recall, precision):
            ax.annotate(f"{t:g}", (r, p), textcoords="offset points", xytext=(4, 3), fontsize=7)
    for label, (r, p) in (marks or {}).items():
        ax.plot(r, p, "s", ms=6, label=label)
    lo = min([np.nanmin(np.r_[r, p]) for r, p in curves.values()] + [v for m in (marks or {}).values() for v in m])
    lo = max(0.0, np.floor(20 * lo - 1) / 20)
    if target is not None:
        ax.fill_between([target[0], 1.0], target[1], 1.0, color="tab:green", alpha=0.15, label="target")
    r = np.linspace(0.01, 1.0, 200)
    for f1 in f1_levels:
        p = f1 * r / np.maximum(2 * r - f1, 1e-9)
        ok = (2 * r > f1) & (p <= 1.0)
        ax.plot(r[ok], p[ok], "--", lw=0.8, color="grey")
        ax.annotate(f"F1 {f1:g}", (r[ok][-1], p[ok][-1]), fontsize=7, color="grey", xytext=(-28, 4),
                    textcoords="offset points")
    ax.set(xlim=(lo, 1.0), ylim=(lo, 1.0), xlabel="recall", ylabel="precision", title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


#: The detections :func:`dem_bowls` looks under, and the random places it compares them with.
DEM_CHECK_KINDS = ("on frame-truth rims", "on obscured rims", "false rims", "random places")


def ground_circles(run_dir: Path, meta: dict, rim_sets) -> list[np.ndarray]:
    """Per array of rims in ``rim_sets``, the world ``(x, y, radius)`` (m) of each: its centre pixel through the
    depth map of the frame whose JSON is ``meta`` (read once for all of them), its semi-major axis scaled by depth
    over focal length; rows whose centre sees no surface are left out."""
    depth = np.load(run_dir / "frames" / meta["depth"])
    K = np.array(meta["K"], dtype=float)
    world = backproject_depth(depth, K, meta["R_cw"], meta["t_cw"])
    h, w = depth.shape
    out = []
    for ellipses in rim_sets:
        u = np.clip(np.round(ellipses[:, 0]).astype(int), 0, w - 1)
        v = np.clip(np.round(ellipses[:, 1]).astype(int), 0, h - 1)
        z = depth[v, u]
        ok = np.isfinite(z)
        out.append(np.column_stack([world[v, u, :2], ellipses[:, 2] * z / K[0, 0]])[ok])
    return out


def dem_bowls(tile, circles: dict[str, np.ndarray]) -> dict[str, tuple[float, float]]:
    """Per kind of ground circles ``(x, y, radius)`` (m) on the terrain ``tile``: the fraction that lie on a bowl it
    would call prominent (``terrain.generate.prominent``, of the depth ``terrain.catalogue.measure_rims`` finds
    about each circle) and their median depth over diameter; kinds with no circle on the tile are left out."""
    out = {}
    for kind, c in circles.items():
        x, y, r = np.asarray(c, dtype=float).reshape(-1, 3).T
        z, normal, _ = rim_planes(tile.dem, tile.spacing_m, tile.origin_m, x, y, r)
        depth = measure_rims(tile.dem, tile.spacing_m, tile.origin_m, x, y, r, z, normal)[1]
        on = np.isfinite(depth)
        if on.any():
            out[kind] = (float(np.mean(prominent(depth[on], 2 * r[on], tile.params))),
                         float(np.median(depth[on] / (2 * r[on]))))
    return out


def obscured_crests(tile):
    """The rims of the craters flagged obscured, as the DEM holds them now: centres (M, 3), normals (M, 3) and the
    crest radius (M,) that ``measure_rims`` finds about each catalogue centre (rows where it finds none left out)."""
    cat = tile.catalogue
    sel = np.flatnonzero(cat.obscured & ~cat.destroyed & ~cat.erased)
    centres = np.column_stack([cat.x, cat.y, cat.z])[sel]
    normals = np.column_stack([cat.nx, cat.ny, cat.nz])[sel]
    crest = measure_rims(tile.dem, tile.spacing_m, tile.origin_m, cat.x[sel], cat.y[sel], cat.diameter[sel] / 2,
                         cat.z[sel], normals)[0]
    ok = np.isfinite(crest) & (crest > 0)
    return centres[ok], normals[ok], crest[ok]


def projected_rims(meta: dict, centres, normals, radii) -> np.ndarray:
    """The rims (world circles) that lie in front of the camera of the frame whose JSON is ``meta``, as image
    ellipses (rows of x, y, a, b, theta)."""
    K, R, t = (np.array(meta[k], dtype=float) for k in ("K", "R_cw", "t_cw"))
    E, ok = project_crater_ellipses(centres, normals, radii, K, R, t)
    return E[ok]


#: Where a false rim lies, in the order tested. Obscured rims are drawn, but the DEM's rim or depth disagrees with
#: their catalogue's (terrain.catalogue.rim_visible).
FALSE_RIM_CAUSES = ("obscured rim, wrong size", "obscured rim, off centre", "surviving rim, wrong size",
                    "surviving rim, off centre", "destroyed or erased rim", "no rim")


def false_rim_causes(false, frame) -> dict[str, int]:
    """How many of the ``false`` rims (matching no drawn rim) lie concentric with a drawn rim (centre within
    0.25 a) but of the wrong size, within 0.6 a of a drawn rim of the right size (within 1.4 x), on the rim of
    a destroyed or erased crater (the matching gate), or on none; keys :data:`FALSE_RIM_CAUSES`."""
    out = dict.fromkeys(FALSE_RIM_CAUSES, 0)
    drawn = frame.drawn
    for f in false:
        d = np.hypot(*(drawn[:, :2] - f[:2]).T) / drawn[:, 2]
        same_size = np.abs(np.log(f[2] / drawn[:, 2])) < np.log(1.4)
        for how, near in (("wrong size", d <= 0.25), ("off centre", (d <= 0.6) & same_size)):
            if near.any():
                nearest = np.flatnonzero(near)[np.argmin(d[near])]
                out[f"{'obscured' if frame.drawn_obscured[nearest] else 'surviving'} rim, {how}"] += 1
                break
        else:
            out["destroyed or erased rim" if match_gate(f[None], frame.destroyed).any() else "no rim"] += 1
    return out


if __name__ == "__main__":
    main()
