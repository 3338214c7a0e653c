"""Navigation in the loop: terrain -> render -> detect -> identify -> pose -> score, frame by frame.

A `World` is what a worker loads once per terrain (the renderer with its Mitsuba scene, the true catalogue and
the map navigation matches against, with its index); frames then flow through `render_frame`,
`navigate_frame` and `score_frame`. `run_scene` drives them over local processes or a Dask cluster and writes
each frame's files as soon as it arrives, so that a failed or crashed frame loses nothing else.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from .config import Scene, SceneError, load_scene
from .frames import FrameSpec, visible_craters
from .io import write_csv, write_json, write_npy

__all__ = ["World", "prepare_terrain", "load_world", "render_frame", "navigate_frame", "score_frame", "match_gate",
           "match_ellipses", "degrade_catalogue", "write_frame", "frame_paths"]

# An accepted pose this far from the truth counts as a wrong pose: far outside what any verified pose's own
# covariance allows at these altitudes, yet small enough to catch a twin solution or a mismatched crater set.
WRONG_POSITION_FRAC = 0.03
WRONG_ATTITUDE_DEG = 1.0


@dataclasses.dataclass
class World:
    """Everything a worker holds across frames of one terrain."""

    scene: Scene
    K: np.ndarray
    truth: object          # nav Catalogue of the surviving craters (ground truth)
    on_dem: object         # every crater whose rim is on the DEM, surviving or not (scores precision)
    nav_map: object        # the catalogue navigation matches against (true or degraded)
    renderer: object
    index: object = None   # identification index over nav_map, built on first use

    @property
    def size(self) -> tuple[int, int]:
        cam = self.scene.model.camera
        return cam.width, cam.height


def prepare_terrain(scene: Scene, terrain_dir: Path, *, seed: int | None = None, params=None):
    """Generate the scene's terrain (or that of ``params``, its ``[terrain]`` changed) and write CONTRACT.md's
    terrain files into ``terrain_dir``. A parameter that generation refuses (``max_craters`` below the expected
    count) raises a `SceneError` naming the file."""
    from craternav import terrain as T

    try:
        tile = T.generate(params or scene.terrain, seed=scene.seed if seed is None else seed)
    except ValueError as exc:
        raise SceneError(f"{scene.path}: [terrain] {exc}") from None
    T.write_terrain(tile, terrain_dir)
    return tile


def degrade_catalogue(catalogue, spec, seed: int, extent_m: float | None = None):
    """The map as an orbital survey would give it: position and diameter errors, missing and spurious craters.

    Parameters
    ----------
    catalogue : craternav.nav.catalogue.Catalogue
        The true catalogue.
    spec : MapSpec
        ``position_sigma_m`` (horizontal), ``diameter_sigma_frac`` (relative), ``missing_frac`` (dropped at
        random), ``spurious_frac`` (extra craters drawn from the catalogue's own diameters, placed uniformly over
        ``extent_m`` or the catalogue's bounding box), ``min_diameter_m`` (smaller ones left out).
    """
    from craternav.nav.catalogue import Catalogue

    rng = np.random.default_rng([seed, 7])
    ids, centers, normals, radii = (np.array(v) for v in (catalogue.ids, catalogue.centers, catalogue.normals,
                                                          catalogue.radii))
    keep = (2 * radii >= spec.min_diameter_m) & (rng.random(len(ids)) >= spec.missing_frac)
    ids, centers, normals, radii = ids[keep], centers[keep].astype(float), normals[keep], radii[keep].astype(float)
    if spec.position_sigma_m > 0:
        centers[:, :2] += rng.normal(0, spec.position_sigma_m, (len(ids), 2))
    if spec.diameter_sigma_frac > 0:
        radii = radii * np.clip(1 + rng.normal(0, spec.diameter_sigma_frac, len(ids)), 0.2, None)
    n_fake = int(round(spec.spurious_frac * len(ids)))
    if n_fake and len(ids):
        lo, hi = centers[:, :2].min(0), centers[:, :2].max(0)
        if extent_m is not None:
            lo, hi = np.full(2, -extent_m / 2), np.full(2, extent_m / 2)
        fake_c = np.column_stack([rng.uniform(lo, hi, (n_fake, 2)), np.full(n_fake, np.median(centers[:, 2]))])
        fake_r = rng.choice(radii, n_fake)
        start = int(ids.max()) + 1 if np.issubdtype(ids.dtype, np.integer) else 0
        ids = np.concatenate([ids, np.arange(start, start + n_fake)])
        centers = np.vstack([centers, fake_c])
        normals = np.vstack([normals, np.tile([0.0, 0.0, 1.0], (n_fake, 1))])
        radii = np.concatenate([radii, fake_r])
    return Catalogue(ids=ids, centers=centers, normals=normals, radii=radii)


_WORLDS: dict[tuple, World] = {}


def load_world(scene_path: str | Path, terrain_dir: str | Path) -> World:
    """Load (once per process) the renderer and catalogues of a scene whose terrain is in ``terrain_dir``."""
    key = (str(Path(scene_path).resolve()), str(Path(terrain_dir).resolve()))
    if key in _WORLDS:
        return _WORLDS[key]
    from craternav import terrain as T
    from craternav.nav.catalogue import Catalogue, read_catalogue_csv
    from craternav.render import Renderer

    scene = load_scene(scene_path)
    m = scene.model
    tile = T.read_terrain(terrain_dir)
    vertices, faces = tile.mesh_arrays()
    renderer = Renderer(vertices, faces, width=m.camera.width, height=m.camera.height, spp=m.render.spp,
                        bsdf=m.render.bsdf, bsdf_params=dict(m.render.bsdf_params), sun_model=m.sun.model,
                        heightfield_shape=tile.dem.shape if m.render.shadow_rays == "cells" else None)
    truth = read_catalogue_csv(Path(terrain_dir) / "craters.csv")
    drawn = tile.catalogue.subset(tile.catalogue.in_tile & ~tile.catalogue.destroyed & ~tile.catalogue.erased)
    on_dem = Catalogue(drawn.id, drawn.centers, drawn.normals, drawn.radius)
    extent = float(tile.dem.shape[1] * tile.spacing_m)
    nav_map = degrade_catalogue(truth, m.nav.map, scene.seed, extent)
    world = World(scene, m.camera.K(), truth, on_dem, nav_map, renderer)
    _WORLDS.clear()  # one terrain per worker at a time: a long sweep of scenes must not pile up scenes
    _WORLDS[key] = world
    return world


def render_frame(world: World, spec: FrameSpec, with_mask: bool = False) -> dict:
    """Render one frame and its truth: the sensor image, z-depth, normals, visible rims and, when asked (datasets),
    the per-pixel crater-id mask, which costs a good part of a second at 1024 x 1024."""
    from craternav.render import crater_id_mask, expose, sun_direction

    m = world.scene.model
    t0 = time.perf_counter()
    sun_w = sun_direction(spec.sun_azimuth_deg, spec.sun_elevation_deg)
    result = world.renderer.render(world.K, spec.R_cw, spec.t_cw, sun_w, irradiance_w_m2=m.sun.irradiance_w_m2,
                                   seed=spec.seed)
    image = expose(result.radiance, world.scene.sensor, seed=spec.seed)
    width, height = world.size
    cat = world.truth
    ids, ellipses = visible_craters(cat.ids, cat.centers, cat.normals, cat.radii, world.K, spec.R_cw, spec.t_cw,
                                    width, height, result.depth, radiance=result.radiance)
    mask = (crater_id_mask(result.depth, world.K, spec.R_cw, spec.t_cw, cat.ids, cat.centers, cat.normals,
                           cat.radii) if with_mask else None)
    real = world.on_dem
    real_ids, real_ellipses = visible_craters(real.ids, real.centers, real.normals, real.radii, world.K, spec.R_cw,
                                              spec.t_cw, width, height, result.depth, whole_rim=False,
                                              radiance=result.radiance)
    return {
        "image": image, "depth": result.depth, "normals": result.normals, "mask": mask,
        "sun_direction_w": sun_w, "truth_ids": ids, "truth_ellipses": ellipses, "real_ids": real_ids,
        "real_ellipses": real_ellipses, "real_surviving": np.isin(real_ids, cat.ids),
        "t_render_s": time.perf_counter() - t0,
    }


def _pose_prior(spec: FrameSpec, nav_spec, seed: int, previous=None):
    """The frame's pose prior, as an upstream filter would hand it over; None for lost in space.

    ``prior = "truth"``: drawn around the true pose with the configured sigmas. ``prior = "previous"``: the last
    accepted estimate ``previous = (FrameSpec, PoseEstimate)`` carried to this frame by the true motion between
    the two, as dead reckoning gives it, with an error drawn from the configured sigmas on top; its covariance is
    the estimate's, turned with the camera, plus those sigmas squared. None before the first accepted pose.
    """
    from craternav.nav.crlb import perturbed_poses
    from craternav.nav.identify import PosePrior

    if nav_spec.prior == "none" or (nav_spec.prior == "previous" and previous is None):
        return None
    sig_p, sig_a = nav_spec.prior_position_sigma_m, math.radians(nav_spec.prior_attitude_sigma_deg)
    cov = np.diag([sig_p**2] * 3 + [sig_a**2] * 3)
    R_c, p_c = spec.R_cw, spec.position
    if nav_spec.prior == "previous":
        last, estimate = previous
        # The attitude error is a rotation of the camera frame (R_true = exp([w]_x) R): the motion turns it too.
        dR = spec.R_cw @ last.R_cw.T
        R_c, p_c = dR @ estimate.R, estimate.position + (spec.position - last.position)
        if estimate.covariance is not None:
            turn = np.zeros((6, 6))
            turn[:3, :3], turn[3:, 3:] = np.eye(3), dR
            cov = cov + turn @ estimate.covariance @ turn.T
    rng = np.random.default_rng([seed, 3])
    delta = np.concatenate([rng.normal(0, sig_p, 3), rng.normal(0, sig_a, 3)])
    R, position = perturbed_poses(R_c, p_c, delta)
    return PosePrior(R_cw=R, t_cw=-R @ position, covariance=cov)


def navigate_frame(world: World, spec: FrameSpec, image: np.ndarray, sun_direction_w: np.ndarray,
                   previous=None) -> dict:
    """Detect craters in the image, identify them against the map and estimate the pose.

    ``previous``: the last frame with an accepted pose and its estimate, ``(FrameSpec, PoseEstimate)``, for
    ``prior = "previous"``.
    """
    from craternav.nav.detect import detect_craters, image_sun_azimuth_deg
    from craternav.nav.identify import CatalogueIndex, identify

    nav = world.scene.model.nav
    t0 = time.perf_counter()
    sun_az = None
    if nav.sun_azimuth == "known":
        ground = spec.position - np.array([0.0, 0.0, spec.position[2]])
        sun_az = image_sun_azimuth_deg(sun_direction_w, world.K, spec.R_cw, spec.t_cw, ground)
    detections = detect_craters(image, sun_azimuth_image_deg=sun_az, method=nav.detector)
    t1 = time.perf_counter()
    if world.index is None:
        world.index = CatalogueIndex(world.nav_map)
    prior = _pose_prior(spec, nav, spec.seed, previous)
    ident = identify(detections, world.index, world.K, prior=prior, seed=spec.seed, min_score=nav.identify_min_score)
    t2 = time.perf_counter()
    return {"detections": detections, "identification": ident,
            "t_detect_s": t1 - t0, "t_identify_s": t2 - t1}


def match_gate(found: np.ndarray, rims: np.ndarray, *, centre_frac: float = 0.25,
               size_ratio: float = 1.4) -> np.ndarray:
    """(N_found, N_rims) booleans: which found ellipses may match which rims (not yet one to one).

    A pair may match when the centres lie within ``centre_frac`` of the rim's semi-major axis (at least 2 px) and
    the semi-major axes differ by less than the factor ``size_ratio``.
    """
    found, rims = np.asarray(found, float).reshape(-1, 5), np.asarray(rims, float).reshape(-1, 5)
    return _gate(_centre_distances(found, rims), found, rims, centre_frac, size_ratio)


def _centre_distances(found: np.ndarray, rims: np.ndarray) -> np.ndarray:
    """(N_found, N_rims) distances between the ellipses' centres."""
    return np.hypot(found[:, None, 0] - rims[None, :, 0], found[:, None, 1] - rims[None, :, 1])


def _gate(d, found, rims, centre_frac: float, size_ratio: float) -> np.ndarray:
    """:func:`match_gate` from the centre distances ``d`` (N_found, N_rims), which matching needs too."""
    ratio = found[:, None, 2] / rims[None, :, 2]
    return (d <= np.maximum(centre_frac * rims[None, :, 2], 2.0)) & (ratio < size_ratio) & (ratio > 1 / size_ratio)


def match_ellipses(truth: np.ndarray, found: np.ndarray, *, centre_frac: float = 0.25, size_ratio: float = 1.4):
    """One-to-one matching of found ellipses to true ones: ``(i_truth, j_found)`` index arrays.

    The pairs that :func:`match_gate` allows are assigned by least centre distance
    (`scipy.optimize.linear_sum_assignment`).
    """
    from scipy.optimize import linear_sum_assignment

    if len(truth) == 0 or len(found) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    d = _centre_distances(found, truth)
    ok = _gate(d, found, truth, centre_frac, size_ratio).T
    cost = np.where(ok, d.T, 1e9)
    i, j = linear_sum_assignment(cost)
    keep = ok[i, j]
    return i[keep], j[keep]


def score_frame(spec: FrameSpec, truth_ids, truth_ellipses, nav: dict | None, min_diameter_px: float,
                real_ellipses=None, real_ids=None) -> dict:
    """One row of ``results.csv``: detection recall and precision, identification and pose errors.

    Recall counts the visible catalogue rims of at least ``min_diameter_px`` that a detection matches;
    precision counts the detections of at least that size that match a visible rim of ``real_ellipses`` (every
    crater on the DEM, also those the catalogue leaves out as obscured and those cut by the frame's border; the
    catalogue's own when not given). An identification is right where its detection lies on the rim of the
    crater it names, as the true pose projects it (``real_ids`` name those rims; a catalogue crater cut by the
    border is in them, not in the frame truth).
    """
    from craternav.nav.crlb import rotation_angle

    altitude = float(spec.position[2])
    row = {"frame": spec.index, "altitude_m": altitude, "sun_azimuth_deg": spec.sun_azimuth_deg,
           "sun_elevation_deg": spec.sun_elevation_deg,
           "n_truth": int(np.sum(2 * truth_ellipses[:, 2] >= min_diameter_px)) if len(truth_ellipses) else 0}
    if nav is None:
        return row
    det = nav["detections"].ellipses
    it, jf = match_ellipses(truth_ellipses, det)
    big_t = 2 * truth_ellipses[:, 2] >= min_diameter_px if len(truth_ellipses) else np.zeros(0, bool)
    big_f = 2 * det[:, 2] >= min_diameter_px
    matched_t = np.zeros(len(truth_ellipses), bool)
    matched_t[it] = True
    matched_f = np.zeros(len(det), bool)
    matched_f[match_ellipses(truth_ellipses if real_ellipses is None else real_ellipses, det)[1]] = True
    err = det[jf, :2] - truth_ellipses[it, :2]
    big_pairs = big_t[it]
    row.update({
        "n_detected": int(len(det)),
        "recall": float(matched_t[big_t].mean()) if big_t.any() else None,
        "precision": float(matched_f[big_f].mean()) if big_f.any() else None,
        "centre_rms_px": float(np.sqrt(np.mean(np.sum(err[big_pairs] ** 2, 1)))) if big_pairs.any() else None,
    })
    ident = nav["identification"]
    pairs = list(ident.matches.items())
    row["n_identified"] = len(pairs)
    used = det[[d for d, _ in pairs], 2] if pairs else np.zeros(0)
    row["median_crater_px"] = float(np.median(2 * used)) if len(used) else None
    rim_ids, rims = (truth_ids, truth_ellipses) if real_ids is None else (real_ids, real_ellipses)
    rim_of = {cid: k for k, cid in enumerate(np.asarray(rim_ids).tolist())}
    row["n_correct_ids"] = sum(1 for d, cid in pairs
                               if cid in rim_of and match_gate(det[d], rims[rim_of[cid]])[0, 0])
    pose = ident.pose
    row["pose_ok"] = pose is not None
    row["status"] = "ok" if pose is not None else (ident.reason or "no pose")
    row["mode"] = ident.mode
    if pose is not None:
        pos_err = float(np.linalg.norm(pose.position - spec.position))
        att_err = math.degrees(float(rotation_angle(pose.R, spec.R_cw)))
        row.update({"position_error_m": pos_err, "position_error_pct_alt": 100 * pos_err / altitude,
                    "attitude_error_deg": att_err,
                    "wrong_pose": bool(pos_err > WRONG_POSITION_FRAC * altitude or att_err > WRONG_ATTITUDE_DEG)})
    else:
        row["wrong_pose"] = False
    row.update({k: nav[k] for k in ("t_detect_s", "t_identify_s")})
    return row


def frame_paths(out_dir: Path, index: int) -> dict[str, Path]:
    """Where a frame's files go (CONTRACT.md): ``frames/NNNNNN.{png,depth.npy,json}`` plus extras."""
    base = Path(out_dir) / "frames" / f"{index:06d}"
    return {"image": base.with_suffix(".png"), "depth": Path(f"{base}.depth.npy"),
            "normals": Path(f"{base}.normals.npy"), "mask": Path(f"{base}.mask.png"),
            "drawn": Path(f"{base}.drawn.csv"), "json": base.with_suffix(".json")}


def write_frame(out_dir: Path, world_K: np.ndarray, spec: FrameSpec, rendered: dict, nav: dict | None = None) -> Path:
    """Write a frame's files (with normals and mask where it was rendered with a mask); the JSON goes last, so
    that its presence means the frame is whole."""
    from craternav.render import write_png16

    paths = frame_paths(out_dir, spec.index)
    paths["image"].parent.mkdir(parents=True, exist_ok=True)
    write_png16(paths["image"], rendered["image"])
    write_npy(paths["depth"], rendered["depth"].astype(np.float32))
    truth = {
        "image": paths["image"].name, "depth": paths["depth"].name,
        "K": world_K, "R_cw": spec.R_cw, "t_cw": spec.t_cw, "position_w": spec.position,
        "sun_direction_w": rendered["sun_direction_w"], "sun_azimuth_deg": spec.sun_azimuth_deg,
        "sun_elevation_deg": spec.sun_elevation_deg, "seed": spec.seed,
        "craters": [{"id": _id(i), "ellipse": e} for i, e in zip(rendered["truth_ids"], rendered["truth_ellipses"])],
        "craters_drawn": paths["drawn"].name,
    }
    # Every rim on the DEM in view, also those the catalogue leaves out as obscured and those cut by the border
    # (what a detection's precision is scored against, score_frame): thousands, so a CSV beside the JSON.
    write_csv(paths["drawn"], [(_id(i), *e, int(s)) for i, e, s in zip(rendered["real_ids"],
                                                                      rendered["real_ellipses"].tolist(),
                                                                      rendered["real_surviving"])], DRAWN_COLUMNS)
    if rendered["mask"] is not None:
        write_npy(paths["normals"], rendered["normals"].astype(np.float16))
        write_png16(paths["mask"], (rendered["mask"] + 1).astype(np.uint16))
        truth.update({"normals": paths["normals"].name, "mask": paths["mask"].name})
    if nav is not None:
        pose = nav["identification"].pose
        truth["estimate"] = None if pose is None else {"R_cw": pose.R, "t_cw": pose.t,
                                                       "covariance": getattr(pose, "covariance", None)}
        truth["detections"] = nav["detections"].ellipses
        truth["identified"] = {str(k): _id(v) for k, v in nav["identification"].matches.items()}
    return write_json(paths["json"], truth)


#: Columns of a frame's ``NNNNNN.drawn.csv``: every rim drawn on the DEM in view, ``surviving`` 1 where the
#: catalogue (the frame truth) holds it.
DRAWN_COLUMNS = ("id", "x", "y", "a", "b", "theta", "surviving")


def _id(value):
    return int(value) if isinstance(value, (int, np.integer)) else str(value)


def write_results(out_dir: Path, rows: list[dict]) -> Path:
    columns = ["frame", "status", "mode", "altitude_m", "sun_azimuth_deg", "sun_elevation_deg", "n_truth",
               "n_detected", "recall", "precision", "centre_rms_px", "n_identified", "n_correct_ids",
               "median_crater_px", "pose_ok",
               "position_error_m", "position_error_pct_alt", "attitude_error_deg", "wrong_pose",
               "t_render_s", "t_detect_s", "t_identify_s", "t_total_s"]
    return write_csv(Path(out_dir) / "results.csv", sorted(rows, key=lambda r: r["frame"]), columns)
