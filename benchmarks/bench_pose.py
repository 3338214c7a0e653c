"""Pose benchmark: time per solve for N = 4, 10, 50 craters, and the Table 1 Monte Carlo (1000 trials).

Prints each figure beside its target (issue 2). Timings are wall-clock on this machine, best of
several repeats, with the CPU time of the same repeats beside them (the machine is shared: CPU time is
the steadier figure), and the load average at the start; the Monte Carlo runs the seed's nominal condition (r = 100 m rims seen from 2000 m,
Table 1 noise) and the descent condition at 2000 m (eq. 19 tilt noise), 1000 trials each.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

from craternav.nav.catalogue import Catalogue
from craternav.nav.conics import ellipse_to_conic, project_crater_ellipses
from craternav.nav.pose import TABLE1_SIGMA, estimate_pose, solve_linear, solve_pnp_centres
from craternav.nav.types import wrap_angle
from craternav.scenes.montecarlo import load_study, simulate, summarise

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "table1.toml"


def _scene(cfg, n, seed):
    rng = np.random.default_rng(seed)
    K, R, p = cfg.camera().K, cfg.attitude(), np.array(cfg.position_m)
    ground = p - R[2] * (p[2] / R[2][2])
    while True:
        c = np.c_[ground[:2] + rng.uniform(-600, 600, (n, 2)), np.zeros(n)]
        nrm = np.tile([0.0, 0.0, 1.0], (n, 1))
        r = rng.uniform(40, 100, n)
        e, ok = project_crater_ellipses(c, nrm, r, K, R, -R @ p)
        if ok.all():
            m = e + rng.normal(size=e.shape) * TABLE1_SIGMA
            swap = m[:, 3] > m[:, 2]
            m[swap] = m[swap][:, [0, 1, 3, 2, 4]]
            m[swap, 4] += np.pi / 2
            m[:, 4] = wrap_angle(m[:, 4])
            m[:, 3] = np.maximum(m[:, 3], 0.5)
            return K, Catalogue(np.arange(n), c, nrm, r), m


def _time_us(fn, repeats=7, min_time=0.3) -> tuple[float, float]:
    """Best wall and best CPU microseconds per call over ``repeats`` timed batches."""
    fn()
    best, best_cpu = np.inf, np.inf
    for _ in range(repeats):
        k, t0, c0 = 0, time.perf_counter(), time.process_time()
        while True:
            fn()
            k += 1
            dt = time.perf_counter() - t0
            if dt > min_time / repeats:
                break
        best, best_cpu = min(best, dt / k), min(best_cpu, (time.process_time() - c0) / k)
    return best * 1e6, best_cpu * 1e6


def _line(label, value, unit, target=None, ok=None, extra=""):
    mark = "" if target is None else f"   target {target}: {'met' if ok else 'MISSED'}"
    print(f"  {label:<52s} {value:>10.2f} {unit}{extra}{mark}")


def main():
    cfg = load_study(SCENE)
    print(f"load average {os.getloadavg()[0]:.2f} (1 min) on {os.cpu_count()} cores")
    print("Time per solve (microseconds, wall, best of repeats; CPU time beside it; craters on z = 0, "
          "Table 1 camera and noise)")
    # solve_linear's input is conics: its target is on the solver alone; the line with the conversion of the
    # measured ellipses and the catalogue's rims to conics is printed beside it.
    targets = {("linear", 4): 200.0, ("mle", 4): 10_000.0, ("mle", 50): 50_000.0}
    for n in (4, 10, 50):
        # Several geometries per N: the multi-start search costs more on some than others.
        scenes = [_scene(cfg, n, seed) for seed in range(5)]
        given = [(ellipse_to_conic(m), cat.plane_conics()) for _, cat, m in scenes]
        for name, fn in (
            ("linear", None),
            ("linear + to conics", lambda K, cat, m: solve_linear(ellipse_to_conic(m), cat.plane_conics(), K)),
            ("pnp", lambda K, cat, m: solve_pnp_centres(m, cat, K)),
            ("mle", lambda K, cat, m: estimate_pose(m, cat, K, sigma=TABLE1_SIGMA)),
            ("mle, default sigma", lambda K, cat, m: estimate_pose(m, cat, K)),
        ):
            if fn is None:  # the solver alone, without converting ellipses and rims to conics
                calls = [lambda s=s, g=g: solve_linear(g[0], g[1], s[0]) for s, g in zip(scenes, given)]
            else:
                calls = [lambda s=s: fn(*s) for s in scenes]
            us, cpu = (float(x) for x in np.median([_time_us(c, repeats=3, min_time=0.1) for c in calls], axis=0))
            target = targets.get((name, n))
            _line(f"{name:<20s} N = {n}", us, "us", None if target is None else f"<= {target:.0f} us",
                  target is not None and us <= target, extra=f"  (CPU {cpu:9.1f} us)")

    print("\nMonte Carlo, 1000 trials per condition (the nominal Table 1 condition and the 2000 m descent step)")
    sub = dataclasses.replace(cfg, size_radius_m=(100.0,), alt_altitude_m=(2000.0,))
    rows, wall = simulate(sub, progress=False)
    _line(f"wall time, {len(sub.conditions()) * sub.trials} trials x 3 solvers, {sub.workers} workers", wall, "s")
    for cond in summarise(rows, sub):
        s = cond["solvers"]
        print(f"  [{cond['sweep']} = {cond['value']:g}]  CRLB RMS: position {cond['crlb_pos_rms_m']:.1f} m, "
              f"attitude {cond['crlb_att_rms_deg']:.2f} deg")
        for name in ("linear", "pnp", "mle"):
            print(f"    {name:<7s} position RMSE {s[name]['pos_rmse_m']:9.1f} m ({s[name]['pos_rmse_over_crlb']:6.2f} x CRLB)"
                  f"   attitude RMSE {s[name]['att_rmse_deg']:7.2f} deg ({s[name]['att_rmse_over_crlb']:6.2f} x CRLB)"
                  f"   outliers {s[name]['outliers']}, failures {s[name]['failures']}")
        if cond["sweep"] == "size":
            m, lin = s["mle"], s["linear"]
            _line("estimate_pose position RMSE / CRLB", m["pos_rmse_over_crlb"], "", "<= 1.1", m["pos_rmse_over_crlb"] <= 1.1)
            _line("estimate_pose attitude RMSE / CRLB", m["att_rmse_over_crlb"], "", "<= 1.1", m["att_rmse_over_crlb"] <= 1.1)
            gain = lin["pos_rmse_m"] / m["pos_rmse_m"]
            _line("solve_linear / estimate_pose position RMSE", gain, "x", ">= 20", gain >= 20)
            _line("estimate_pose catastrophic outliers (> 5 x CRLB)", m["outliers"], "", "0", m["outliers"] == 0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
