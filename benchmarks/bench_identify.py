"""Crater identification figures beside the issue's targets (issue 5).

A flat-site catalogue of 10,000 craters (nav.synthetic.synthetic_catalogue, N(>r) ~ r^-2, 50-1500 m
radii over 60 km x 60 km), the Table 1 camera (1024 x 1024 px, 45 deg) at 4-60 km altitude, tilted up to
25 deg. Detections are the catalogue rims projected with >= 20 px diameter, with 0.5 px Gaussian noise
(the detector's measured accuracy is better; see bench_detect.py), optionally with 30 % of them replaced
by random false ellipses. A pose is wrong when its position error exceeds 2 % of the altitude or its
attitude error 1 deg.
"""

from __future__ import annotations

import os
import time
import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from craternav.nav.crlb import rotation_angle
from craternav.nav.identify import CatalogueIndex, PosePrior, identify
from craternav.nav.synthetic import nadir_pose, synthetic_catalogue, synthetic_detections
from craternav.nav.types import Camera

K = Camera.table1().K


def views(n, seed, alt=(4000.0, 60000.0)):
    rng = np.random.default_rng(seed)
    for k in range(n):
        a = float(np.exp(rng.uniform(np.log(alt[0]), np.log(alt[1]))))
        R, _ = nadir_pose(a, rng.uniform(0, 25), rng.uniform(-180, 180))
        pos = np.r_[rng.uniform(-22_000, 22_000, 2), a]
        yield k, R, -R @ pos, pos


def wrong(res, R, pos):
    return (np.linalg.norm(res.pose.position - pos) > 0.02 * pos[2]
            or np.degrees(rotation_angle(res.pose.R, R)) > 1.0)


def run(index, n, seed, false_fraction=0.0, prior=False, loose=False):
    """Identify ``n`` views: lost in space, or with a pose prior of 1 % of the altitude and 0.2 deg, 0.5 % off in
    position; ``loose``: of 8 % and 1.5 deg, off by as much as it says, and without the lost-in-space fallback."""
    out = {"eligible": 0, "correct": 0, "accepted": 0, "wrong": 0, "ms": [], "cpu_ms": []}
    rng = np.random.default_rng(seed + 99)
    for k, R, t, pos in views(n, seed):
        det, truth = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, false_fraction=false_fraction,
                                          seed=seed * 100_000 + k)
        pr = None
        if loose:
            R_p = Rotation.from_rotvec(rng.normal(0, np.radians(1.5), 3)).as_matrix() @ R
            p0 = pos + rng.normal(0, 0.08 * pos[2], 3)
            pr = PosePrior(R_cw=R_p, t_cw=-R_p @ p0, position_sigma_m=0.08 * pos[2], attitude_sigma_rad=np.radians(1.5))
        elif prior:
            p0 = pos + rng.normal(0, 0.005 * pos[2], 3)
            pr = PosePrior(R_cw=R, t_cw=-R @ p0, position_sigma_m=0.01 * pos[2], attitude_sigma_rad=np.radians(0.2))
        t0, c0 = time.perf_counter(), time.process_time()
        res = identify(det, index, K, prior=pr, seed=k, fallback_lost_in_space=not loose)
        out["ms"].append(1000 * (time.perf_counter() - t0))
        out["cpu_ms"].append(1000 * (time.process_time() - c0))
        n_true = int(np.sum(truth >= 0))
        eligible = n_true >= 6
        out["eligible"] += eligible
        if res.ok:
            out["accepted"] += 1
            bad = wrong(res, R, pos)
            out["wrong"] += bad
            ids_ok = np.mean(truth[res.detection_index] == res.catalogue_index) >= 0.95
            out["correct"] += eligible and not bad and ids_ok
    return out


def main():
    warnings.simplefilter("ignore", RuntimeWarning)
    print(f"load average {os.getloadavg()[0]:.2f} (1 min) on {os.cpu_count()} cores")
    t0 = time.perf_counter()
    cat = synthetic_catalogue(10_000, half_extent_m=30_000.0, seed=0)
    index = CatalogueIndex(cat)
    print(f"catalogue index: {len(cat)} craters, {len(index)} triads, built in {time.perf_counter() - t0:.1f} s (once)")

    r = run(index, 200, seed=1)
    print(f"lost in space, 0.5 px noise: correct in {r['correct']}/{r['eligible']} frames with >= 6 detections "
          f"= {r['correct'] / max(r['eligible'], 1):.3f} (target >= 0.95); wrong poses {r['wrong']}")
    print(f"  time per frame: median {np.median(r['ms']):.0f} ms, 95th percentile {np.percentile(r['ms'], 95):.0f} ms "
          f"(target <= 100 ms against 10,000 craters); CPU time median {np.median(r['cpu_ms']):.0f} ms, "
          f"95th percentile {np.percentile(r['cpu_ms'], 95):.0f} ms")

    r = run(index, 1000, seed=2, false_fraction=0.3)
    print(f"1000 trials, 30 % false detections: accepted wrong poses {r['wrong']} (target 0), "
          f"poses accepted {r['accepted']}/1000, correct {r['correct']}/{r['eligible']} eligible; "
          f"median {np.median(r['ms']):.0f} ms, 95th percentile {np.percentile(r['ms'], 95):.0f} ms "
          f"(CPU median {np.median(r['cpu_ms']):.0f} ms)")

    for false_fraction in (0.0, 0.3):
        r = run(index, 100, seed=3, false_fraction=false_fraction, prior=True)
        print(f"with a pose prior (1 % of altitude, 0.2 deg), {100 * false_fraction:.0f} % false detections: correct "
              f"{r['correct']}/{r['eligible']}, wrong {r['wrong']}, median {np.median(r['ms']):.0f} ms")
    r = run(index, 100, seed=4, false_fraction=0.3, loose=True)
    print(f"with a loose pose prior (8 % of altitude, 1.5 deg, drawn that far off; prior mode alone, its matches "
          f"sought under one image similarity), 30 % false detections: correct {r['correct']}/{r['eligible']}, "
          f"wrong {r['wrong']}, median {np.median(r['ms']):.0f} ms")


if __name__ == "__main__":
    main()
