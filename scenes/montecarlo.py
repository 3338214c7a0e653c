"""The seed's Monte Carlo study (Gao et al. 2015, Table 1, figures 5-8), for every pose solver.

``run_study(scene, out_dir)`` reads a scene file such as ``scenes/table1.toml`` and runs, for each
condition of its two sweeps, ``trials`` random crater layouts with the paper's noise on the image
ellipses, solving each with the seed's linear method, OpenCV PnP on the centres and the project's
maximum-likelihood estimator; the Cramer-Rao bound of each trial's geometry is computed alongside.
It writes ``trials.csv`` (one row per trial and solver), ``summary.json`` and four PNG figures:
position and attitude error against crater size (figures 5-6) and against altitude (figures 7-8).

References
----------
.. [1] Gao, Shao, Leng, Xi, "An attitude and position determination algorithm of lander based on
       craters", J. Deep Space Exploration 2(3):241-245, 2015, Table 1, eq. 19, figures 5-8.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace

import numpy as np

from craternav.nav.conics import ellipse_to_conic, plane_conics, project_crater_ellipses
from craternav.nav.crlb import crlb_covariance, rotation_angle
from craternav.nav.pose import estimate_pose, solve_linear, solve_pnp_centres
from craternav.nav.types import Camera, wrap_angle

from .config import check_keys, read_scene_toml
from .frames import attitude_to_R_cw
from .io import atomic_write_bytes

__all__ = ["StudyConfig", "load_study", "run_study", "simulate", "summarise", "write_figures", "SOLVERS"]

SOLVERS = ("linear", "pnp", "mle")
# The least value of each integer field.
_INT_LEAST = {"width_px": 1, "height_px": 1, "count": 3, "trials": 1, "seed": 0, "workers": 1}
# Trials times conditions: the study holds every row until it writes trials.csv, about 6 kB a trial (measured: its
# three rows as dicts, then their CSV text), so 1,000,000 need some 6 GB, well within a 24 GB machine.
MAX_TRIAL_CONDITIONS = 1_000_000
# Values per sweep: enough for any figure, and leaving each condition at least 500 trials of the bound above.
MAX_SWEEP_VALUES = 1000
# A trial counts as a catastrophic outlier when its position error exceeds this many CRLB RMS.
OUTLIER_FACTOR = 5.0


def _finite_number(x) -> bool:
    """Whether ``x`` is a finite int or float; not a bool, which TOML's ``true`` would give."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _finite_tuple(v) -> bool:
    """Whether ``v`` is a tuple (a list in the scene file, not a single number) of finite numbers."""
    return isinstance(v, tuple) and all(map(_finite_number, v))


@dataclass(frozen=True)
class StudyConfig:
    """The parameters of the Monte Carlo study (see ``scenes/table1.toml`` for their meaning)."""

    width_px: int
    height_px: int
    fov_deg: float
    attitude_deg: tuple
    position_m: tuple
    center_px: float
    axis_px: float
    tilt_deg: float
    count: int
    spread_fraction: float
    trials: int
    seed: int
    workers: int
    size_radius_m: tuple
    alt_altitude_m: tuple
    alt_radius_m: float
    tilt_arc_px: float
    tilt_arc_noise_px: float

    def __post_init__(self):
        # Integers are checked as such (not bool, not float): 2.5 trials or 1.5 workers would only fail deep inside
        # numpy or the process pool.
        for name, least in _INT_LEAST.items():
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < least:
                raise ValueError(f"{name}: expected an integer >= {least}, got {v!r}")
        positive = ("fov_deg", "center_px", "axis_px", "tilt_deg", "spread_fraction", "alt_radius_m",
                    "tilt_arc_noise_px")
        for name in positive:
            v = getattr(self, name)
            if not _finite_number(v) or v <= 0:
                raise ValueError(f"{name}: expected a number > 0, got {v!r}")
        if not _finite_number(self.tilt_arc_px) or self.tilt_arc_px < 0:
            raise ValueError(f"tilt_arc_px: expected a number >= 0, got {self.tilt_arc_px!r}")
        for name, n in (("attitude_deg", 3), ("position_m", 3)):
            v = getattr(self, name)
            if not _finite_tuple(v) or len(v) != n:
                raise ValueError(f"{name}: expected {n} finite numbers, got {v!r}")
        if self.position_m[2] <= 0:
            raise ValueError(f"position_m: expected a positive altitude (z), got {self.position_m[2]!r}")
        for name in ("size_radius_m", "alt_altitude_m"):
            v = getattr(self, name)
            if not _finite_tuple(v) or not 0 < len(v) <= MAX_SWEEP_VALUES or min(v) <= 0:
                raise ValueError(f"{name}: expected a non-empty list of at most {MAX_SWEEP_VALUES} numbers > 0, "
                                 f"got {v!r}")
        most = MAX_TRIAL_CONDITIONS // len(self.conditions())
        if self.trials > most:
            raise ValueError(f"trials: expected an integer from 1 to {most} (every trial's rows are held in memory, "
                             f"about 6 kB each: at most {MAX_TRIAL_CONDITIONS:,} trials over the "
                             f"{len(self.conditions())} conditions), got {self.trials!r}")
        K, R = self.camera().K, self.attitude()  # the camera's own errors (fov_deg) name their field
        # The craters are laid out around the point where the optical axis meets the ground; 1e-9 rather than 0, as
        # [90, 0, 0] leaves the axis level but for a rounding error of either sign.
        if -R[2, 2] < 1e-9:
            off_nadir = math.degrees(math.acos(max(-1.0, min(1.0, -R[2, 2]))))
            raise ValueError(f"attitude_deg: expected a camera that sees the ground (its optical axis below the "
                             f"horizon), got {list(self.attitude_deg)}, {off_nadir:.1f} deg from nadir")
        # One trial's geometry per condition, so that craters which cannot be placed, or a pose without a bound,
        # fail here, before any output, rather than in a worker mid-run. Seeded apart from the study's seed, on
        # which validity then does not depend.
        rng = np.random.default_rng(0)
        for sweep, value in self.conditions():
            _geometry(self, R, K, sweep, value, rng)

    def camera(self) -> Camera:
        return Camera.from_fov(self.width_px, self.height_px, self.fov_deg)

    def attitude(self) -> np.ndarray:
        """``R_cw``: the nadir camera turned about its own x, y, z axes by ``attitude_deg``."""
        return attitude_to_R_cw(*self.attitude_deg)

    def conditions(self) -> list[tuple[str, float]]:
        return [("size", float(r)) for r in self.size_radius_m] + [("altitude", float(h)) for h in self.alt_altitude_m]


_KEYS = {
    "camera": {"width_px": "width_px", "height_px": "height_px", "fov_deg": "fov_deg"},
    "pose": {"attitude_deg": "attitude_deg", "position_m": "position_m"},
    "noise": {"center_px": "center_px", "axis_px": "axis_px", "tilt_deg": "tilt_deg"},
    "craters": {"count": "count", "spread_fraction": "spread_fraction"},
    "study": {"trials": "trials", "seed": "seed", "workers": "workers"},
    "size_sweep": {"radius_m": "size_radius_m"},
    "altitude_sweep": {"altitude_m": "alt_altitude_m", "radius_m": "alt_radius_m", "tilt_arc_px": "tilt_arc_px",
                       "tilt_arc_noise_px": "tilt_arc_noise_px"},
}

_FIELD_KEYS = {field: (table, key) for table, keys in _KEYS.items() for key, field in keys.items()}


def load_study(scene_path) -> StudyConfig:
    """Read and validate a Monte Carlo scene file; errors name the file and the key."""
    path = os.fspath(scene_path)
    doc = read_scene_toml(path)
    kind = doc.get("kind")
    if kind != "montecarlo":
        # Say what the file is rather than which study key it lacks first: a loop scene has none of them.
        what = " but a loop scene; run it with craternav run" if kind in (None, "loop") else ""
        raise ValueError(f'{path}: not a Monte Carlo study (expected kind = "montecarlo", '
                         f'got {"none" if kind is None else repr(kind)}){what}')
    kwargs = {}
    for table, keys in _KEYS.items():
        section = doc.get(table)
        if not isinstance(section, dict):
            raise ValueError(f"{path}: expected a [{table}] table")
        check_keys(section, keys, path, table)
        for key, field in keys.items():
            if key not in section:
                raise ValueError(f"{path}: [{table}.{key}] expected a value, got none")
            value = section[key]
            kwargs[field] = tuple(value) if isinstance(value, list) else value
    # After the tables: a misspelt table name is reported as the table it should have been.
    check_keys(doc, ("kind", *_KEYS), path)
    try:
        return StudyConfig(**kwargs)
    except ValueError as exc:
        raise _named(exc, path) from None


def _named(exc: ValueError, path: str, options=()) -> ValueError:
    """A StudyConfig error (``field: what``) naming the file and ``[table.key]``, or ``--field`` where the value is
    the command line's (one of ``options``)."""
    field, _, what = str(exc).partition(": ")
    if field in options:
        return ValueError(f"--{field}: {what}")
    if field not in _FIELD_KEYS:
        return ValueError(f"{path}: {exc}")
    table, key = _FIELD_KEYS[field]
    return ValueError(f"{path}: [{table}.{key}] {what}")


# ------------------------------------------------------------------------------------------- one trial


# The field of each sweep's values, named in a condition's errors.
_SWEEP_FIELD = {"size": "size_radius_m", "altitude": "alt_altitude_m"}
# A layout's checks in the order made, and the keys that decide whether a draw passes each.
_REJECTED = {
    "overlapping rims": "fewer [craters.count], a larger [craters.spread_fraction] or smaller craters",
    "near-collinear centres": "more [craters.count]",
    "a rim not wholly in the image": "a smaller [craters.spread_fraction], fewer [craters.count], craters of another "
                                     "size, a larger [camera.width_px], [camera.height_px] or [camera.fov_deg], "
                                     "or a more nadir [pose.attitude_deg]",
}


def _layout(cfg: StudyConfig, R, K, sweep: str, value: float, rng):
    """The camera position of a condition and its craters: rim centres on z = 0 around the optical axis' ground
    point, every rim inside the image, no overlaps, centres not near-collinear (redrawn until so)."""
    p = np.array(cfg.position_m, dtype=float)
    if sweep == "altitude":
        p[2] = value
    radius = value if sweep == "size" else cfg.alt_radius_m
    axis_w = R[2]  # optical axis in the world
    ground = p - axis_w * (p[2] / axis_w[2])
    half = cfg.spread_fraction * p[2]
    n = np.tile([0.0, 0.0, 1.0], (cfg.count, 1))
    r = np.full(cfg.count, radius)
    t = -R @ p
    last_px = np.array([cfg.width_px - 1, cfg.height_px - 1])
    rejected = dict.fromkeys(_REJECTED, 0)
    for _ in range(10000):
        c = np.c_[ground[:2] + rng.uniform(-half, half, (cfg.count, 2)), np.zeros(cfg.count)]
        d = np.linalg.norm(c[:, None, :2] - c[None, :, :2], axis=-1) + np.eye(cfg.count) * 1e18
        if d.min() <= 2.2 * radius:
            rejected["overlapping rims"] += 1
            continue
        s = np.linalg.svd(c[:, :2] - c[:, :2].mean(axis=0), compute_uv=False)
        if s[1] < 0.2 * s[0]:
            rejected["near-collinear centres"] += 1
            continue
        # The centres first, cheaply: a rim wholly in the image has its centre's image in it too.
        q = (c - p) @ (K @ R).T  # homogeneous pixels: (u, v) = q[:2] / q[2]
        if np.any(q[:, 2] <= 0) or np.any((q[:, :2] < 0) | (q[:, :2] > last_px * q[:, 2:])):
            rejected["a rim not wholly in the image"] += 1
            continue
        e, ok = project_crater_ellipses(c, n, r, K, R, t)
        if ok.all() and np.all(e[:, :2] - e[:, 2:3] >= 0) and np.all(e[:, :2] + e[:, 2:3] <= last_px):
            return p, c, n, r, e
        rejected["a rim not wholly in the image"] += 1
    # The last check that any draw reached is what stops them all: draws pass the checks before it.
    cause = [k for k, v in rejected.items() if v][-1]
    raise ValueError(f"{_SWEEP_FIELD[sweep]}: expected craters that can be laid out, got no layout of {cfg.count} "
                     f"craters of {radius:g} m at {p[2]:g} m altitude in 10000 draws ({rejected[cause]} failed on "
                     f"{cause}, the furthest check reached: {_REJECTED[cause]} may fit)")


def _geometry(cfg: StudyConfig, R, K, sweep: str, value: float, rng):
    """A trial's layout (see :func:`_layout`) and the Cramer-Rao covariance of its pose."""
    p, c, n, r, e = _layout(cfg, R, K, sweep, value, rng)
    try:
        crlb = crlb_covariance(c, n, r, K, R, -R @ p, _sigma(e, sweep, cfg))
    except ValueError as exc:
        raise ValueError(f"{_SWEEP_FIELD[sweep]}: expected a pose with a Cramer-Rao bound, got none at {value:g} m "
                         f"({exc}): a camera at nadir, no roll or pitch in [pose.attitude_deg], sees every rim as "
                         f"a circle, whose tilt is undefined; or a sigma in [noise] or "
                         f"[altitude_sweep.tilt_arc_noise_px] is too small") from None
    return p, c, n, r, e, crlb


def _tilt_sigma_eq19(b, cfg: StudyConfig):
    """Standard deviation of eq. 19's tilt noise, linearised: sigma_dl / sqrt(b^2 - l^2), capped at pi/2."""
    return np.minimum(np.pi / 2, cfg.tilt_arc_noise_px / np.sqrt(np.maximum(b**2 - cfg.tilt_arc_px**2, 1e-12)))


def _measure(true_e, sweep: str, cfg: StudyConfig, rng):
    """Noisy ellipses in canonical form (a >= b, theta wrapped) and the sigma the MLE is given."""
    m = true_e.copy()
    m[:, :2] += rng.normal(0.0, cfg.center_px, (len(m), 2))
    m[:, 2:4] += rng.normal(0.0, cfg.axis_px, (len(m), 2))
    if sweep == "size":
        m[:, 4] += rng.normal(0.0, math.radians(cfg.tilt_deg), len(m))
    else:
        b, l = true_e[:, 3], cfg.tilt_arc_px
        dl = rng.normal(0.0, cfg.tilt_arc_noise_px, len(m))
        m[:, 4] += np.arcsin(np.clip((l + dl) / b, -1, 1)) - np.arcsin(np.clip(l / b, -1, 1))
    # A detector reports a >= b > 0: swap the axes where noise reversed them; keep b at least 0.5 px.
    m[:, 2:4] = np.maximum(m[:, 2:4], 0.5)
    swap = m[:, 3] > m[:, 2]
    m[swap] = m[swap][:, [0, 1, 3, 2, 4]]
    m[swap, 4] += np.pi / 2
    m[:, 4] = wrap_angle(m[:, 4])
    return m


def _sigma(e, sweep: str, cfg: StudyConfig) -> np.ndarray:
    sig = np.empty((len(e), 5))
    sig[:, :2] = cfg.center_px
    sig[:, 2:4] = cfg.axis_px
    sig[:, 4] = math.radians(cfg.tilt_deg) if sweep == "size" else _tilt_sigma_eq19(e[:, 3], cfg)
    return sig


def _trial(cfg: StudyConfig, index: int, sweep: str, value: float, trial: int) -> list[dict]:
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, index, trial]))
    K = cfg.camera().K
    R = cfg.attitude()
    p, c, n, r, e, crlb = _geometry(cfg, R, K, sweep, value, rng)
    meas = _measure(e, sweep, cfg, rng)
    crlb_pos = float(np.sqrt(np.trace(crlb[:3, :3])))
    crlb_att = float(np.degrees(np.sqrt(np.trace(crlb[3:, 3:]))))
    conics, planes = ellipse_to_conic(meas), plane_conics(c, r)
    solvers = {
        "linear": lambda: solve_linear(conics, planes, K),
        "pnp": lambda: solve_pnp_centres(conics, planes, K),
        "mle": lambda: estimate_pose(conics, planes, K, sigma=_sigma(meas, sweep, cfg)),
    }
    rows = []
    for name in SOLVERS:
        row = {"sweep": sweep, "condition": index, "value": value, "trial": trial, "solver": name,
               "crlb_pos_m": crlb_pos, "crlb_att_deg": crlb_att}
        t0 = time.perf_counter()
        try:
            est = solvers[name]()
        except ValueError as exc:  # a degenerate geometry is reported, and scored as a failure
            row.update(ok=False, error=str(exc), solve_ms=1e3 * (time.perf_counter() - t0))
            row.update({k: float("nan") for k in ("pos_err_m", "att_err_deg", "ex_m", "ey_m", "ez_m", "chi2")})
            rows.append(row)
            continue
        dt = 1e3 * (time.perf_counter() - t0)
        dp = est.position - p
        row.update(ok=True, error="", solve_ms=dt, pos_err_m=float(np.linalg.norm(dp)),
                   att_err_deg=float(np.degrees(rotation_angle(est.R, R))),
                   ex_m=float(dp[0]), ey_m=float(dp[1]), ez_m=float(dp[2]), chi2=float(est.cost))
        rows.append(row)
    return rows


def _chunk(args) -> list[dict]:
    cfg, index, sweep, value, trials = args
    return [row for trial in trials for row in _trial(cfg, index, sweep, value, trial)]


# --------------------------------------------------------------------------------------------- outputs

_COLUMNS = ("sweep", "condition", "value", "trial", "solver", "ok", "pos_err_m", "att_err_deg", "ex_m", "ey_m",
            "ez_m", "chi2", "crlb_pos_m", "crlb_att_deg", "solve_ms", "error")


def _rms(x) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def summarise(rows: list[dict], cfg: StudyConfig) -> list[dict]:
    """Per condition and solver: RMSEs, their ratio to the CRLB RMS, failures, outliers, solve time."""
    out = []
    for index, (sweep, value) in enumerate(cfg.conditions()):
        sub = [r for r in rows if r["condition"] == index]
        first = [r for r in sub if r["solver"] == SOLVERS[0]]
        crlb_pos = _rms([r["crlb_pos_m"] for r in first])
        crlb_att = _rms([r["crlb_att_deg"] for r in first])
        entry = {"sweep": sweep, "value": value, "trials": len(first), "crlb_pos_rms_m": crlb_pos,
                 "crlb_att_rms_deg": crlb_att, "solvers": {}}
        for name in SOLVERS:
            s = [r for r in sub if r["solver"] == name]
            good = [r for r in s if r["ok"]]
            pos = np.array([r["pos_err_m"] for r in good])
            att = np.array([r["att_err_deg"] for r in good])
            outliers = sum(1 for r in s if not r["ok"] or r["pos_err_m"] > OUTLIER_FACTOR * r["crlb_pos_m"])
            entry["solvers"][name] = {
                "failures": len(s) - len(good),
                "pos_rmse_m": _rms(pos), "att_rmse_deg": _rms(att),
                "pos_median_m": float(np.median(pos)) if pos.size else float("nan"),
                "pos_max_m": float(pos.max()) if pos.size else float("nan"),
                "pos_rmse_over_crlb": _rms(pos) / crlb_pos, "att_rmse_over_crlb": _rms(att) / crlb_att,
                "outliers": outliers,
                "mean_solve_ms": float(np.mean([r["solve_ms"] for r in s])),
            }
        out.append(entry)
    return out


_STYLE = {"linear": ("tab:red", "o", "linear (seed)"), "pnp": ("tab:orange", "s", "cv2.solvePnP, centres"),
          "mle": ("tab:blue", "^", "estimate_pose (MLE)")}


def _plot(conditions: list[dict], sweep: str, key: str, crlb_key: str, claim: float, ylabel: str, xlabel: str,
          title: str, path: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sub = [c for c in conditions if c["sweep"] == sweep]
    x = [c["value"] for c in sub]
    fig, ax = plt.subplots(figsize=(6.0, 4.2), dpi=120)
    for name in SOLVERS:
        colour, marker, label = _STYLE[name]
        ax.plot(x, [c["solvers"][name][key] for c in sub], marker=marker, color=colour, label=label)
    ax.plot(x, [c[crlb_key] for c in sub], "k--", label="Cramer-Rao bound")
    unit = "m" if key.startswith("pos") else "deg"
    ax.axhline(claim, color="0.5", linestyle=":", label=f"paper's claim ({claim:g} {unit})")
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    if sweep == "altitude":
        ax.invert_xaxis()  # descending, as in the paper
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


_FIGURES = (
    ("size", "pos_rmse_m", "crlb_pos_rms_m", 100.0, "position RMSE (m)", "crater radius (m)",
     "Position error against crater size (cf. Gao et al. fig. 5)", "size_position.png"),
    ("size", "att_rmse_deg", "crlb_att_rms_deg", 1.0, "attitude RMSE (deg)", "crater radius (m)",
     "Attitude error against crater size (cf. fig. 6)", "size_attitude.png"),
    ("altitude", "pos_rmse_m", "crlb_pos_rms_m", 100.0, "position RMSE (m)", "altitude (m)",
     "Position error while descending, eq. 19 tilt noise (cf. fig. 7)", "altitude_position.png"),
    ("altitude", "att_rmse_deg", "crlb_att_rms_deg", 1.0, "attitude RMSE (deg)", "altitude (m)",
     "Attitude error while descending, eq. 19 tilt noise (cf. fig. 8)", "altitude_attitude.png"),
)


def write_figures(conditions: list[dict], out_dir):
    """The four PNG figures (errors against size and altitude, per solver, with the CRLB and the
    paper's claim of 100 m and 1 deg) from :func:`summarise`'s conditions."""
    for sweep, key, crlb_key, claim, ylabel, xlabel, title, name in _FIGURES:
        _plot(conditions, sweep, key, crlb_key, claim, ylabel, xlabel, title, os.path.join(os.fspath(out_dir), name))


def simulate(cfg: StudyConfig, *, progress: bool = True) -> tuple[list[dict], float]:
    """Every trial of every condition of ``cfg``: rows (one per trial and solver) and the wall time (s).

    Trials are seeded by ``(seed, condition, trial)``, so the rows do not depend on ``cfg.workers``.
    """
    from tqdm import tqdm

    chunk = max(1, min(50, cfg.trials // 4))
    jobs = [(cfg, i, sweep, value, list(range(s, min(s + chunk, cfg.trials))))
            for i, (sweep, value) in enumerate(cfg.conditions()) for s in range(0, cfg.trials, chunk)]
    t0 = time.perf_counter()
    rows = []
    with tqdm(total=len(cfg.conditions()) * cfg.trials, disable=not progress, desc="montecarlo", unit="trial") as bar:
        # No more processes than cores or jobs: more would not be faster, and each holds its own numpy and OpenCV.
        workers = min(cfg.workers, len(jobs), os.cpu_count() or 1)
        if workers > 1:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                for job, result in zip(jobs, pool.map(_chunk, jobs)):
                    rows.extend(result)
                    bar.update(len(job[4]))
        else:
            for job in jobs:
                rows.extend(_chunk(job))
                bar.update(len(job[4]))
    return rows, time.perf_counter() - t0


def run_study(scene_path, out_dir, *, trials=None, seed=None, progress=True, workers=None) -> dict:
    """Run the Monte Carlo study of a scene file and write its outputs.

    Parameters
    ----------
    scene_path : path
        A scene file with the tables of ``scenes/table1.toml``.
    out_dir : path
        Created if missing, once the study is valid (and removed again, if it was, when the run fails before
        writing into it); receives ``trials.csv``, ``summary.json``, ``size_position.png``,
        ``size_attitude.png``, ``altitude_position.png``, ``altitude_attitude.png``.
    trials, seed, workers : int, optional
        Override the scene's ``[study]`` values; their errors name them as the command line's ``--trials``,
        ``--seed``. Results depend on ``seed`` and ``trials`` only.
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    path = os.fspath(scene_path)
    cfg = load_study(path)
    overrides = {k: v for k, v in (("trials", trials), ("seed", seed), ("workers", workers)) if v is not None}
    try:
        cfg = replace(cfg, **overrides)
    except ValueError as exc:
        raise _named(exc, path, overrides) from None
    # Made only once the study is valid; removed again (those folders it made, while empty) if the run fails.
    made = _missing_folders(os.fspath(out_dir))
    os.makedirs(out_dir, exist_ok=True)
    try:
        return _write_study(cfg, path, out_dir, progress)
    except BaseException:
        for folder in made:  # deepest first; a folder holding anything is kept
            try:
                os.rmdir(folder)
            except OSError:
                break
        raise


def _missing_folders(path: str) -> list[str]:
    """The folders ``os.makedirs(path)`` would make, deepest first."""
    path, missing = os.path.abspath(path), []
    while not os.path.exists(path):
        missing.append(path)
        path = os.path.dirname(path)
    return missing


def _write_study(cfg: StudyConfig, scene_path: str, out_dir, progress: bool) -> dict:
    """Simulate ``cfg`` and write :func:`run_study`'s outputs into ``out_dir``, which exists."""
    try:
        rows, wall = simulate(cfg, progress=progress)
    except ValueError as exc:  # a later trial's geometry failed where the one checked on load did not
        raise _named(exc, scene_path) from None
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_bytes(os.path.join(out_dir, "trials.csv"), buf.getvalue().encode())

    conditions = summarise(rows, cfg)
    import cv2
    import scipy

    summary = {
        "scene": os.fspath(scene_path),
        "config": asdict(cfg),
        "wall_time_s": wall,
        "outlier_definition": f"failure, or position error > {OUTLIER_FACTOR} x the trial's CRLB position RMS",
        "conditions": conditions,
        "versions": {"numpy": np.__version__, "scipy": scipy.__version__, "opencv": cv2.__version__},
    }
    atomic_write_bytes(os.path.join(out_dir, "summary.json"), json.dumps(summary, indent=2).encode())
    write_figures(conditions, out_dir)
    return summary
