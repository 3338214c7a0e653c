"""Crater identification: which catalogue crater is each detection, verified by the pose it implies.

Two entry points, one verification:

- With a pose prior (the previous frame, an uncertain initial state): the catalogue's rims are predicted
  in the image with the prior pose, their uncertainty propagated from the prior's 6x6 covariance; pairs
  that pass a chi-square gate on the predicted centre and axes are scored with the Gaussian-angle
  ellipse distance and assigned one-to-one (``scipy.optimize.linear_sum_assignment``). Where the
  detections hold many rims the map does not, most such pairs are wrong; then the pairs that agree on one
  image motion (a prior's error moves the predicted rims nearly alike: a shift, scaled and rolled where its
  altitude or yaw is off; found by RANSAC [3]_ over two pairs at a time) are posed from their centres and
  grown as a lost-in-space hypothesis is.
- Lost in space: projective invariants of crater triads (:mod:`craternav.nav.invariants`) in a k-d tree
  built once per catalogue (:class:`CatalogueIndex`, every triad in its three cyclic orders); image triads
  query it with the nearest-neighbour distance ratio (their descriptors from the detections with each shape
  drawn towards the frame's median, as a detector measures shapes less well than centres); hypotheses are
  ranked by how many other triad matches vote for the same correspondences and, where the best voted few do
  not settle the frame, by how many detections they explain around their triad (an affine check of all
  hypotheses at once); each is posed from its three centres (PnP) and grown into the largest consistent
  set of detections (RANSAC-style): grown, re-posed from what it explains (robustly, so that a wrong match
  or two cannot tilt the pose) and grown again until the set stops growing. Which detections form triads
  decides whether a right triad is among them, so a frame that gets no pose is searched once more with
  triads of more neighbours.

Every identification is verified with :func:`craternav.nav.pose.estimate_pose` and a chi-square test of every
matched ellipse's residual against its uncertainty, and of their sum, and of the deleted residuals of the worst
matches (each against the pose solved without it: a wrong match can pass against a pose it pulled); then three
guards against a pose that is consistent but wrong: the pose's own covariance must be tight (a weak geometry is
re-solved from more matches or refused), the number of matches must be far above what chance gives in this
field (Poisson, chance level measured by shifting the predicted rims across the image), and the large rims the
pose predicts in view must mostly be detected, also by the doubtful detections that ``min_score`` keeps out of
matching (negative evidence against a pose in the wrong place or a twin of the right one). With a prior, the
pose must also lie within it (:func:`prior_distance`). A frame that fails gets no pose
(``Identification.pose is None`` with the reason), never a wrong one.

References
----------
.. [1] J. A. Christian, H. Derksen, R. Watkins, "Lunar crater identification in digital images",
       J. Astronaut. Sci. 68:1056-1144, 2021 (triad invariants, the Gaussian-angle distance, eq. 140ff).
.. [2] D. G. Lowe, "Distinctive image features from scale-invariant keypoints", IJCV 60(2), 2004
       (the nearest-neighbour distance ratio).
.. [3] M. A. Fischler, R. C. Bolles, "Random sample consensus", CACM 24(6):381-395, 1981.
.. [4] Gao, Shao, Leng, Xi, J. Deep Space Exploration 2(3):241-245, 2015 (descriptor, k-d tree, NNDR).
.. [5] O. Chum, J. Matas, J. Kittler, "Locally optimized RANSAC", DAGM 2003, LNCS 2781:236-243.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from itertools import islice

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from scipy.stats import chi2, poisson

from .catalogue import Catalogue
from .conics import ellipse_to_conic, rim_ellipses, rim_plane_bases, rims_seen_from_above, shrunk_shapes
from .crlb import perturbed_poses
from .detections import Detections
from .invariants import DESCRIPTOR_SIZE, cyclic_descriptors, cyclic_rotations, ordered_triads, triad_descriptors
from .pose import PoseEstimate, estimate_pose, solve_pnp_centres
from .types import intrinsic_matrix, set_read_only_fields, wrap_angle

__all__ = [
    "PosePrior",
    "CatalogueIndex",
    "IdentifyParams",
    "Identification",
    "identify",
    "gaussian_angle_distance",
    "prior_distance",
    "tracking_prior",
    "ellipse_chi2",
]


# ------------------------------------------------------------------------------------------ values


@dataclass(frozen=True)
class IdentifyParams:
    """Parameters of :func:`identify`.

    Parameters
    ----------
    min_matches : int
        Fewest verified matches for a lost-in-space pose (a wrong pose must explain this many ellipses).
    min_matches_prior : int
        Fewest verified matches with a pose prior.
    alpha : float
        False-rejection rate of the chi-square test of the summed residuals (dof 5 N - 6).
    alpha_each : float
        False-rejection rate of each matched ellipse's chi-square test (dof 5).
    sigma_floor_px : float
        Added in quadrature to the detections' sigmas (px): rims are not perfect circles, catalogues
        not perfect.
    triad_neighbours : int
        Per detection, triads are formed with pairs of its this-many nearest detections at least as large.
        The k-d tree queries grow with the triads, 1.7 times from 4 to 5.
    retry_triad_neighbours : int
        A lost-in-space frame that gets no pose is searched again with triads of this many neighbours
        (no second search when it is not above ``triad_neighbours``), which costs time only where the first
        search failed. Which detections form triads decides whether a right one is among them: in one render of
        the descent scene, its 2500 m frame got its pose from 130 matches with 8, none with 5.
    max_triad_detections : int
        The largest this-many detections form triads (bounds the query time). Lost in space on the descent
        scene (8000 to 500 m): 8 of 16 poses with 60, 14 with 200 (no pose at 1000 and 500 m, where only 27
        and 10 catalogue rims are in view); the default scene's 16 of 16 take 72 ms a frame with 60, 85
        with 200.
    max_descriptor_distance : float
        Largest accepted k-d tree distance between descriptors (arcsinh units, about a relative error).
    descriptor_shape_weight : float
        How much of each detection's own shape its triads' descriptors keep, the rest being the frame's
        median shape (:func:`craternav.nav.conics.shrunk_shapes`; verification uses the detections as they
        are). A detector's axes are off by ~10 % each where its centres are off by 3-4 % of the rim, and the
        invariants feel the shapes: in the descent scene's frames from 4500 to 8000 m, 35-56 % of the right
        triads' descriptors lay beyond ``max_descriptor_distance`` of their catalogue triads as detected,
        12-28 % with 0.3. Lost in space on that scene: 14 of 16 poses with 0, 0.3 and 1.
    nndr : float
        Nearest-neighbour distance ratio: a triad match is kept when the best distance is below this
        fraction of the second best [2]_.
    max_hypotheses : int
        Triad hypotheses posed and grown in each lost-in-space search (the second search, with wider
        triads, skips those the first grew): the ``vote_first_hypotheses`` best voted first, then the rest
        in order of their local support (how many detections they explain around their triad, checked
        for all hypotheses at once), votes breaking ties.
    vote_first_hypotheses : int
        Hypotheses tried by votes alone before the local check is computed (clean frames end there).
    max_verifications : int
        Calls of estimate_pose per frame (each is the full maximum-likelihood fit).
    max_pose_craters : int
        Matches (well spread, large first) that estimate_pose is solved from; all matches are tested.
    max_refine_craters : int
        Matches (chosen the same way) that a verified pose is then refined from, kept where every match
        still passes its gates.
    max_position_sigma_frac : float
        A verified pose is still refused when its position 1-sigma (largest axis of the covariance)
        exceeds this fraction of the range to the matched craters ...
    max_attitude_sigma_deg : float
        ... or its attitude 1-sigma exceeds this (deg): a consistent but weakly determined pose.
    chance_alpha : float
        A pose is refused when its number of matches could arise by chance with probability above this
        (Poisson, at the chance level measured by shifting the predicted rims across the image).
    big_rim_px, min_big_rim_fraction : float
        A pose is refused when fewer than this fraction of the rims it predicts in view with a
        semi-major axis >= big_rim_px (and >= twice the smallest detection) are matched, or lie within the
        chi-square gate of a detection that ``min_score`` kept out of matching (with >= 5 such rims).
        At 0.1 a wrong pose (366 m, 10 deg off) with 17 chi-square-consistent matches passed on a rendered
        default-scene frame, explaining 17 % of its 36 large rims; right poses there explain far more.
        (That pose was the right hypothesis grown from a least-squares pose dragged by two wrong matches;
        growth now re-poses robustly, and that frame gets the right pose from 121 matches:
        tests/test_identify.py.)
        The same large rims are the coarse step of identification with a prior, where matching every rim
        at once fails.
    gate_px : float
        Centre gate (px) for growing a hypothesis from its PnP pose, together with ``gate_rel`` x a.
    gate_rel : float
    prior_alpha : float
        Gate of the prior-mode assignment: pairs whose centre and axes lie outside the prior's
        predicted uncertainty at this rate are not considered; and a pose verified in prior mode is refused
        where it lies outside its prior at this rate (:func:`prior_distance`).
    fallback_lost_in_space : bool
        With a prior that fails verification, try lost in space before giving up.
    image_size : (int, int) or None
        (width, height) px; None means ``2 K[0, 2] + 1`` by ``2 K[1, 2] + 1``.
    min_score : float
        Detections whose crater probability (``Detections.score``) is below this take no part in matching; the
        matches still number the detections as given. The doubtful ones add more false triads than matches: the
        loop uses 0.98 with the shipped verifier (``[nav] identify_min_score``). They still count as the
        detection of a predicted large rim (``min_big_rim_fraction``): 26-30 % of the large rims of two right
        poses of the lighting sweep's frames at sun elevation 25 and 45 deg had a detection above 0.98, and
        87-89 % had one.
    workers : int
        Threads of the descriptor k-d tree query, some 40 % of a lost-in-space frame's time on one thread
        (``scipy.spatial.cKDTree.query``; -1: every CPU). Each query is independent, so the matches do
        not depend on it.
    """

    min_matches: int = 5
    min_matches_prior: int = 4
    alpha: float = 1e-3
    alpha_each: float = 1e-4
    sigma_floor_px: float = 0.5
    triad_neighbours: int = 5
    retry_triad_neighbours: int = 8
    max_triad_detections: int = 200
    max_descriptor_distance: float = 0.5
    descriptor_shape_weight: float = 0.3
    nndr: float = 0.95
    max_hypotheses: int = 60
    vote_first_hypotheses: int = 3
    max_verifications: int = 4
    max_pose_craters: int = 12
    max_refine_craters: int = 60
    max_position_sigma_frac: float = 0.006
    max_attitude_sigma_deg: float = 0.2
    chance_alpha: float = 1e-6
    big_rim_px: float = 10.0
    min_big_rim_fraction: float = 0.3
    gate_px: float = 4.0
    gate_rel: float = 0.1
    prior_alpha: float = 1e-4
    fallback_lost_in_space: bool = True
    image_size: tuple[int, int] | None = None
    min_score: float = 0.0
    workers: int = -1

    def __post_init__(self):
        for name in ("min_matches", "min_matches_prior", "triad_neighbours", "max_triad_detections",
                     "max_hypotheses", "vote_first_hypotheses", "max_verifications", "max_pose_craters",
                     "max_refine_craters"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))  # 60.0 is accepted, and then counts and slices as 60
        v = self.retry_triad_neighbours
        if int(v) != v or v < 0:
            raise ValueError(f"retry_triad_neighbours: expected an integer >= 0 (0: no second search), got {v!r}")
        object.__setattr__(self, "retry_triad_neighbours", int(v))
        if self.min_matches < 4 or self.min_matches_prior < 3:
            raise ValueError("min_matches, min_matches_prior: expected >= 4 and >= 3 (a pose needs 3 rims)")
        for name in ("alpha", "alpha_each", "prior_alpha", "chance_alpha"):
            v = getattr(self, name)
            if not 0 < v < 1:
                raise ValueError(f"{name}: expected a probability in (0, 1), got {v!r}")
        for name in ("sigma_floor_px", "max_descriptor_distance", "gate_px", "gate_rel",
                     "max_position_sigma_frac", "max_attitude_sigma_deg", "big_rim_px", "min_big_rim_fraction"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")
        if not 0 <= self.descriptor_shape_weight <= 1:
            raise ValueError(f"descriptor_shape_weight: expected a value in [0, 1], "
                             f"got {self.descriptor_shape_weight!r}")
        if not 0 <= self.min_score <= 1:
            raise ValueError(f"min_score: expected a value in [0, 1], got {self.min_score!r}")
        if not 0 < self.nndr <= 1:
            raise ValueError(f"nndr: expected a value in (0, 1], got {self.nndr!r}")
        if int(self.workers) != self.workers or not (self.workers == -1 or self.workers >= 1):
            raise ValueError(f"workers: expected -1 (every CPU) or a positive integer, got {self.workers!r}")
        object.__setattr__(self, "workers", int(self.workers))
        if self.image_size is not None and (len(self.image_size) != 2 or min(self.image_size) < 1):
            raise ValueError(f"image_size: expected (width, height) in pixels, got {self.image_size!r}")


@dataclass(frozen=True, eq=False)
class PosePrior:
    """A pose prior: ``x_cam = R_cw x_world + t_cw`` with its uncertainty.

    Give either ``covariance`` (6x6 over camera position (m) then a small rotation of the camera frame
    (rad), as :attr:`PoseEstimate.covariance`), or isotropic ``position_sigma_m`` and
    ``attitude_sigma_rad``.
    """

    R_cw: np.ndarray
    t_cw: np.ndarray
    position_sigma_m: float | None = None
    attitude_sigma_rad: float | None = None
    covariance: np.ndarray | None = None

    def __post_init__(self):
        if self.covariance is None:
            for name in ("position_sigma_m", "attitude_sigma_rad"):
                v = getattr(self, name)
                if v is None or not (math.isfinite(v) and v >= 0):
                    raise ValueError(f"{name}: expected a finite number >= 0 (or give covariance), got {v!r}")
            cov = np.diag([self.position_sigma_m**2] * 3 + [self.attitude_sigma_rad**2] * 3)
            object.__setattr__(self, "covariance", cov)
        R, t, cov = _prior_parts((self.R_cw, self.t_cw, self.covariance))
        set_read_only_fields(self, R_cw=R, t_cw=t, covariance=cov)  # copies: the caller's arrays stay theirs


def tracking_prior(track, frame: int, step_covariance) -> PosePrior:
    """The pose prior of ``frame`` in a sequence, from the poses found in its earlier frames.

    ``track`` holds ``(frame, PoseEstimate)`` pairs in order. From one, the prior is that pose; from two or more,
    the last two extrapolated at their constant velocity per frame, in position and in rotation
    (``R = exp(k [w]_x) R_last``). Its covariance is the last pose's grown by ``step_covariance`` (6x6, position m
    then rotation rad, as :attr:`PoseEstimate.covariance`) for each frame ahead: the random walk of the motion
    that the constant velocity leaves out.
    """
    if not track:
        raise ValueError("track: expected at least one (frame, pose) pair, got none")
    frames = [f for f, _ in track]
    if any(b <= a for a, b in zip(frames, frames[1:])):
        raise ValueError(f"track: expected increasing frame numbers, got {frames}")
    step_covariance = np.asarray(step_covariance, float)
    if step_covariance.shape != (6, 6) or not np.all(np.isfinite(step_covariance)):
        raise ValueError(f"step_covariance: expected a finite 6x6 matrix, got shape {step_covariance.shape}")
    f_last, last = track[-1]
    if last.covariance is None:
        raise ValueError(f"track: expected poses with their covariance, got none for frame {f_last}")
    ahead = frame - f_last
    if ahead < 1:
        raise ValueError(f"frame: expected a frame after the last one tracked ({f_last}), got {frame}")
    R, position = np.asarray(last.R, float), np.asarray(last.position, float)
    if len(track) > 1:
        f_prev, prev = track[-2]
        k = ahead / (f_last - f_prev)
        position = position + k * (position - np.asarray(prev.position, float))
        w = Rotation.from_matrix(R @ np.asarray(prev.R, float).T).as_rotvec()
        R = Rotation.from_rotvec(k * w).as_matrix() @ R
    cov = np.asarray(last.covariance, float) + ahead * step_covariance
    return PosePrior(R_cw=R, t_cw=-R @ position, covariance=cov)


@dataclass(frozen=True, eq=False)
class Identification:
    """The outcome of :func:`identify` for one frame.

    Attributes
    ----------
    detection_index : ndarray of int, shape (M,)
        Matched detections (rows of the Detections).
    catalogue_index : ndarray of int, shape (M,)
        The matched catalogue rows.
    catalogue_ids : ndarray, shape (M,)
        Their catalogue ids.
    pose : PoseEstimate or None
        The verified pose; None when verification failed (then there are no matches either).
    status : str
        ``"ok"``, ``"too_few_detections"``, ``"no_hypothesis"`` or ``"verification_failed"``.
    reason : str
        One line saying why, for a failure; how, for a success.
    chi2_each : ndarray, shape (M,)
        Each match's whitened ellipse residual (chi-square, dof 5) at the verified pose.
    mode : str
        ``"prior"`` or ``"lost_in_space"``.
    """

    detection_index: np.ndarray
    catalogue_index: np.ndarray
    catalogue_ids: np.ndarray
    pose: PoseEstimate | None
    status: str
    reason: str
    chi2_each: np.ndarray = field(default_factory=lambda: np.zeros(0))
    mode: str = ""

    @property
    def ok(self) -> bool:
        """Whether a verified pose was found."""
        return self.pose is not None

    @property
    def matches(self) -> dict:
        """``{detection index: catalogue id}``."""
        return {int(d): (i.item() if hasattr(i, "item") else i) for d, i in zip(self.detection_index, self.catalogue_ids)}


def _failure(status: str, reason: str, mode: str) -> Identification:
    empty = np.zeros(0, dtype=int)
    return Identification(empty, empty, np.zeros(0), None, status, reason, np.zeros(0), mode)


# ------------------------------------------------------------------------------------- primitives


def _gaussian_angle(e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """Gaussian-angle distance of ellipses (..., 5) against (..., 5), broadcast; see gaussian_angle_distance."""

    def shape(e):
        c, s = np.cos(e[..., 4]), np.sin(e[..., 4])
        ia, ib = 1.0 / e[..., 2] ** 2, 1.0 / e[..., 3] ** 2
        return np.stack([np.stack([c * c * ia + s * s * ib, c * s * (ia - ib)], -1),
                         np.stack([c * s * (ia - ib), s * s * ia + c * c * ib], -1)], -2)

    Y1, Y2 = np.broadcast_arrays(shape(e1), shape(e2))
    S = Y1 + Y2
    det1, det2, detS = np.linalg.det(Y1), np.linalg.det(Y2), np.linalg.det(S)
    dy = (e1[..., :2] - e2[..., :2])[..., None]
    M = Y1 @ np.linalg.solve(S, Y2)
    quad = (np.swapaxes(dy, -1, -2) @ M @ dy)[..., 0, 0]
    arg = 2.0 * (det1 * det2) ** 0.25 / np.sqrt(detS) * np.exp(-0.5 * quad)
    return np.arccos(np.clip(arg, -1.0, 1.0))


def gaussian_angle_distance(e1, e2) -> np.ndarray:
    """Gaussian-angle distance (rad) between ellipses, all pairs: (N, 5) x (M, 5) -> (N, M) [1]_.

    With ``Y = R diag(a^-2, b^-2) R^T`` and centres ``y``,
    ``d = arccos{ 2 (|Y_i||Y_j|)^(1/4) / sqrt|Y_i + Y_j| exp[-1/2 (y_i - y_j)^T Y_i (Y_i + Y_j)^-1 Y_j (y_i - y_j)] }``:
    the angle between the two ellipses read as Gaussian densities; 0 for identical ellipses, pi/2 far apart.
    """
    e1 = np.asarray(e1, dtype=float).reshape(-1, 5)
    e2 = np.asarray(e2, dtype=float).reshape(-1, 5)
    return _gaussian_angle(e1[:, None, :], e2[None, :, :])


def ellipse_chi2(measured, predicted, sigma) -> np.ndarray:
    """Per-ellipse chi-square (dof 5) of measured against predicted ellipses, whitened by ``sigma``.

    A measured ``(a, b, theta)`` is also read as ``(b, a, theta + pi/2)`` (the axes of a near-circle can
    swap under noise); the closer reading counts, and the tilt residual is wrapped to [-pi/2, pi/2).
    """
    m = np.asarray(measured, dtype=float).reshape(-1, 5)
    p = np.asarray(predicted, dtype=float).reshape(-1, 5)
    s = np.asarray(sigma, dtype=float).reshape(-1, 5)
    out = []
    for perm, shift in (([0, 1, 2, 3, 4], 0.0), ([0, 1, 3, 2, 4], np.pi / 2)):
        d = m[:, perm] - p
        d[:, 4] = wrap_angle(d[:, 4] + shift)
        out.append(np.sum((d / s[:, perm]) ** 2, axis=1))
    return np.minimum(out[0], out[1])


def _effective_sigma(det: Detections, floor_px: float) -> np.ndarray:
    """Detection sigmas with a floor in quadrature; the tilt's floor follows from the axes' floor."""
    e, s = det.ellipses, det.sigma
    sig = np.sqrt(s**2 + floor_px**2)
    tilt_floor = np.sqrt(2.0) * floor_px / np.maximum(e[:, 2] - e[:, 3], 1e-9)
    sig[:, 4] = np.minimum(np.sqrt(s[:, 4] ** 2 + tilt_floor**2), np.pi)
    return sig


# ----------------------------------------------------------------------------------- catalogue index


class CatalogueIndex:
    """Triad invariants of a catalogue in a k-d tree, built once and reused for every frame.

    Each crater forms triads with pairs of its ``neighbours`` nearest craters of at least
    ``min_size_ratio`` times its radius: the craters that are detected whenever it is (the image forms its
    triads the same way, from detections at least as large). Rims are taken as seen from straight above
    (:func:`craternav.nav.conics.rims_seen_from_above`): where rim planes tilt, as on rough ground, their
    (x, y) circles would put the descriptors off (for the true projected rims of the descent scene's
    2000 m frame: median error 0.22 with circles, 0.07 seen from above).

    Parameters
    ----------
    catalogue : Catalogue
    neighbours : int
    min_size_ratio : float

    Attributes
    ----------
    catalogue, triads (3 T, 3), descriptors (3 T, 7): the T triads in each of their three cyclic orders
    (``cyclic_rotations``, order-major), tree (cKDTree over descriptors), xy_tree (over centres),
    neighbours (N, neighbours): each crater's nearest craters of at least min_size_ratio its radius (-1: none).
    ``len(index)`` is T.
    """

    def __init__(self, catalogue: Catalogue, *, neighbours: int = 12, min_size_ratio: float = 0.7):
        if not isinstance(catalogue, Catalogue):
            raise ValueError(f"catalogue: expected a Catalogue, got {type(catalogue).__name__}")
        if len(catalogue) < 3:
            raise ValueError(f"catalogue: expected at least 3 craters, got {len(catalogue)}")
        if int(neighbours) != neighbours or neighbours < 2:
            raise ValueError(f"neighbours: expected an integer >= 2, got {neighbours!r}")
        if not 0 < min_size_ratio <= 1:
            raise ValueError(f"min_size_ratio: expected a value in (0, 1], got {min_size_ratio!r}")
        self.catalogue = catalogue
        xy = np.asarray(catalogue.centers[:, :2], dtype=float)
        r = np.asarray(catalogue.radii, dtype=float)
        # In a frame moved to the craters' mean: the invariants do not change with it, and a catalogue in
        # projected coordinates (UTM's millions of metres) would leave its conics singular in float64.
        self.conics = rims_seen_from_above(xy - xy.mean(axis=0), catalogue.normals, r)
        self.xy_tree = cKDTree(xy)
        self.max_radius = float(r.max())
        nbr = _larger_neighbours(xy, r, int(neighbours), float(min_size_ratio))
        self.neighbours = nbr
        triads = ordered_triads(xy, _triads_from_neighbours(nbr), +1.0)
        desc = triad_descriptors(self.conics, triads)
        finite = np.all(np.isfinite(desc), axis=1)
        # Every triad in its three cyclic orders, so that a frame's triads are looked up once each, in the
        # order they were formed: a third of the queries, against a tree three times larger, take 64 % of
        # the time (bench_identify's frames, 36 -> 23 ms on one thread), for three times the memory (73 MB
        # of descriptors for 10,000 craters).
        self.triads = cyclic_rotations(triads[finite]).reshape(-1, 3)
        self.descriptors = cyclic_descriptors(desc[finite]).reshape(-1, DESCRIPTOR_SIZE)
        self.tree = cKDTree(self.descriptors)

    def __len__(self) -> int:
        return int(len(self.triads)) // 3


def _larger_neighbours(xy: np.ndarray, r: np.ndarray, k: int, ratio: float) -> np.ndarray:
    """For each point, its k nearest points with radius >= ratio x its own (-1 where fewer exist), (N, k).

    Candidates are searched in size bands (octaves of radius) so that a small crater's large neighbours
    are found without scanning all its small ones.
    """
    n = len(r)
    out = np.full((n, k), -1, dtype=int)
    band = np.floor(np.log2(r / r.min())).astype(int)
    for b in np.unique(band):
        members = np.flatnonzero(band == b)
        # Radii >= ratio * r_i >= ratio * 2^b r_min: every candidate lies in bands >= b + floor(log2 ratio).
        cand = np.flatnonzero(band >= b + int(math.floor(math.log2(ratio))))
        tree = cKDTree(xy[cand])
        want = min(len(cand), 4 * k + 8)
        while True:
            d, j = tree.query(xy[members], k=want)
            j = np.atleast_2d(j).reshape(len(members), -1)
            idx = cand[np.minimum(j, len(cand) - 1)]
            ok = (j < len(cand)) & (idx != members[:, None]) & (r[idx] >= ratio * r[members, None])
            enough = ok.sum(axis=1) >= k
            if np.all(enough) or want >= len(cand):
                break
            want = min(len(cand), want * 2)
        rank = np.cumsum(ok, axis=1)
        for m in range(k):
            col = np.argmax(ok & (rank == m + 1), axis=1)
            has = (ok & (rank == m + 1)).any(axis=1)
            out[members[has], m] = idx[has, col[has]]
    return out


def _triads_from_neighbours(nbr: np.ndarray) -> np.ndarray:
    """Triads (i, j, k) for each row i and pairs j < k of its neighbours (-1 = none), deduplicated."""
    n, k = nbr.shape
    a, b = np.triu_indices(k, 1)
    base = np.repeat(np.arange(n), len(a))
    j = nbr[:, a].ravel()
    kk = nbr[:, b].ravel()
    ok = (j >= 0) & (kk >= 0)
    t = np.column_stack([base[ok], j[ok], kk[ok]])
    return np.unique(np.sort(t, axis=1), axis=0)


# ------------------------------------------------------------------------------------ verification


def _image_size(K, params: IdentifyParams) -> tuple[float, float]:
    if params.image_size is not None:
        return float(params.image_size[0]), float(params.image_size[1])
    return 2.0 * K[0, 2] + 1.0, 2.0 * K[1, 2] + 1.0


def _predict(catalogue: Catalogue, rows: np.ndarray, K, R, t):
    """Predicted image ellipses (n, 5) and validity of catalogue rows under pose (R, t)."""
    u, v = rim_plane_bases(catalogue.normals[rows])
    E, ok = rim_ellipses(K, R, t, catalogue.centers[rows], u, v, catalogue.radii[rows])
    return E, ok & np.all(np.isfinite(E), axis=-1)


def _in_view(index: CatalogueIndex, K, R, t, size) -> np.ndarray:
    """Catalogue rows whose rim centre may project into the image under pose (R, t)."""
    cam = -R.T @ t
    Kinv = np.linalg.inv(K)
    w, h = size
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1], [(w - 1) / 2, (h - 1) / 2, 1]], float)
    rays = (R.T @ (Kinv @ corners.T)).T
    z0 = float(np.median(index.catalogue.centers[:, 2]))
    # The footprint on the site's mean plane; rays above the horizon are cut at a long range.
    lam = np.where(rays[:, 2] < -1e-6, (z0 - cam[2]) / np.minimum(rays[:, 2], -1e-6), np.nan)
    far = 50.0 * abs(cam[2] - z0) + 1.0
    lam = np.where(np.isfinite(lam) & (lam > 0), np.minimum(lam, far), far)
    pts = cam[:2] + lam[:, None] * rays[:, :2]
    centre = pts[4]
    radius = float(np.max(np.hypot(*(pts[:4] - centre).T))) + index.max_radius
    rows = np.asarray(index.xy_tree.query_ball_point(centre, radius), dtype=int)
    return np.sort(rows)


def _predict_with_cov(catalogue: Catalogue, rows: np.ndarray, K, R, t, P):
    """Predicted ellipses (n, 5), their covariance from the pose covariance P (n, 5, 5), and validity.

    The Jacobian in the pose parameters (camera position m, then a rotation rad, as
    :attr:`PoseEstimate.covariance`) is taken by central differences, all poses in one batch.
    """
    p = -R.T @ t
    rng = float(np.median(np.linalg.norm(catalogue.centers[rows] - p, axis=1))) if len(rows) else 1.0
    steps = np.array([1e-4 * rng] * 3 + [1e-6] * 3)
    deltas = np.concatenate([np.zeros((1, 6)), np.diag(steps), -np.diag(steps)])
    Rs, ps = perturbed_poses(np.repeat(R[None], 13, 0), np.repeat(p[None], 13, 0), deltas)
    ts = -np.einsum("sij,sj->si", Rs, ps)
    u, v = rim_plane_bases(catalogue.normals[rows])
    E, ok = rim_ellipses(K, Rs, ts, catalogue.centers[rows], u, v, catalogue.radii[rows])
    ok = np.all(ok, axis=0) & np.all(np.isfinite(E), axis=(0, 2))
    J = (E[1:7] - E[7:13]) / (2 * steps[:, None, None])  # (6, n, 5)
    J[..., 4] = wrap_angle(E[1:7, :, 4] - E[7:13, :, 4]) / (2 * steps[:, None])
    S = np.einsum("kni,kl,lnj->nij", J, P, J)
    return E[0], S, ok


def _spread_subset(e: np.ndarray, m: int) -> np.ndarray:
    """Up to m well-spread, large ellipses: farthest-point sampling from the largest."""
    n = len(e)
    if n <= m:
        return np.arange(n)
    chosen = [int(np.argmax(e[:, 2]))]
    d = np.hypot(e[:, 0] - e[chosen[0], 0], e[:, 1] - e[chosen[0], 1])
    for _ in range(m - 1):
        # Prefer far and large: distance weighted by the square root of the size.
        k = int(np.argmax(d * np.sqrt(e[:, 2])))
        chosen.append(k)
        d = np.minimum(d, np.hypot(e[:, 0] - e[k, 0], e[:, 1] - e[k, 1]))
    return np.array(chosen)


def _match_chi2(det: Detections, sig, cat: Catalogue, K, d_idx, c_idx, R, t, P) -> np.ndarray:
    """Chi-square (5 dof) of each matched ellipse against its prediction from the pose (R, t) of covariance P;
    inf where the rim does not project to an ellipse."""
    E, S, ok = _predict_with_cov(cat, c_idx, K, R, t, P)
    if not np.all(ok):
        return np.where(ok, 0.0, np.inf)
    # Whitened by detection variance plus prediction variance (diagonal: conservative enough at the small
    # pose uncertainty of a verified fit, and keeps the a/b reading rule of ellipse_chi2).
    total_sig = np.sqrt(sig[d_idx] ** 2 + np.clip(np.diagonal(S, axis1=1, axis2=2), 0.0, None))
    return ellipse_chi2(det.ellipses[d_idx], E, total_sig)


def _refine_verified(det, sig, cat, K, d_idx, c_idx, pose, c2, params, gate_each, gate_total):
    """The verified pose refined from up to ``params.max_refine_craters`` of its matches, with their chi2,
    where every match still passes both gates; else ``(pose, c2)`` as verified.

    The verification fits few matches to stay fast while the set may still hold wrong ones; once it is
    verified, the rest of the consistent matches are information the pose should use (on a rendered
    default-scene frame: 0.28 deg attitude error from 12 of 121 matches, 0.05 deg from 60).
    """
    sub = _spread_subset(det.ellipses[d_idx], params.max_refine_craters)
    try:
        refined = estimate_pose(det.ellipses[d_idx[sub]], cat.subset(c_idx[sub]), K, sig[d_idx[sub]],
                                initial=(pose.R, pose.t), refine_only=True)
    except ValueError:
        return pose, c2
    if refined.covariance is None:
        return pose, c2
    c2r = _match_chi2(det, sig, cat, K, d_idx, c_idx, refined.R, refined.t, refined.covariance)
    if np.all(c2r <= gate_each) and float(np.sum(c2r)) <= gate_total:
        return refined, c2r
    return pose, c2


#: Matches of highest chi-square whose deleted residual :func:`_pulled_matches` tests.
DELETED_RESIDUAL_CHECKS = 3


def _pulled_matches(det, sig, cat, K, d_idx, c_idx, pose, c2, params, gate_each, unfitted) -> np.ndarray:
    """Which of the :data:`DELETED_RESIDUAL_CHECKS` matches of highest chi-square fail their gate against the pose
    solved without them (from up to ``params.max_pose_craters`` well-spread others): their deleted residuals.
    ``unfitted`` marks the matches that passed their gate against the pose solved from those others already
    (the verification's fit, which they took no part in): they are not solved for again.

    A wrong match can pass its gate against a pose that it pulled towards itself, where few matches constrain a
    direction of the pose (a nadir view's tilt against its translation): on a lighting-sweep frame at 85 deg sun,
    two detections 6 and 14 px from their craters' rims passed at chi-square 10 and 14 against a pose 1.1 deg off;
    without the worst of them, its chi-square is 33 (gate 25.7). A right match's deleted residual is little larger
    than its residual (frames of 39-104 matches: at most 21).
    """
    pulled = np.zeros(len(d_idx), bool)
    for j in np.argsort(-c2, kind="stable")[:DELETED_RESIDUAL_CHECKS]:
        if unfitted[j]:
            continue
        others = np.delete(np.arange(len(d_idx)), j)
        sub = others[_spread_subset(det.ellipses[d_idx[others]], params.max_pose_craters)]
        try:
            alone = estimate_pose(det.ellipses[d_idx[sub]], cat.subset(c_idx[sub]), K, sig[d_idx[sub]],
                                  initial=(pose.R, pose.t), refine_only=True)
        except ValueError:
            continue
        P = alone.covariance if alone.covariance is not None else np.zeros((6, 6))
        pulled[j] = _match_chi2(det, sig, cat, K, d_idx[j:j + 1], c_idx[j:j + 1], alone.R, alone.t, P)[0] > gate_each
    return pulled


def _verify(det: Detections, sig: np.ndarray, index: CatalogueIndex, K, d_idx, c_idx, params,
            initial=None, min_matches=None):
    """Verify matches: estimate_pose, then a chi-square test of every matched ellipse and of their sum.

    The pose is solved from at most ``params.max_pose_craters`` well-spread matches (the maximum-likelihood
    fit's cost grows with their number); every match, used in the fit or not, is then tested against its
    prediction, whose uncertainty includes the solved pose's covariance. Failing matches that took no
    part in the fit are dropped without solving again (the pose does not depend on them); otherwise the
    failing matches are dropped and the pose solved again, up to ``params.max_verifications`` solves. Where
    every match passes and only their sum fails, the pose is first solved again from more of them.

    Returns (pose or None, d_idx, c_idx, chi2_each or None, reason).
    """
    min_matches = params.min_matches if min_matches is None else min_matches
    cat = index.catalogue
    gate_each = chi2.ppf(1.0 - params.alpha_each, 5)
    reason = "no verification run"
    m_fit = params.max_pose_craters
    for _ in range(params.max_verifications):
        if len(d_idx) < min_matches:
            break
        sub = _spread_subset(det.ellipses[d_idx], m_fit)
        try:
            # The hypothesis's pose is a start in the right basin: refine it rather than search afresh.
            pose = estimate_pose(det.ellipses[d_idx[sub]], cat.subset(c_idx[sub]), K, sig[d_idx[sub]], initial=initial,
                                 refine_only=initial is not None)
        except ValueError as exc:
            return None, d_idx, c_idx, None, f"pose solver refused the matches ({exc})"
        P = pose.covariance if pose.covariance is not None else np.zeros((6, 6))
        c2 = _match_chi2(det, sig, cat, K, d_idx, c_idx, pose.R, pose.t, P)
        bad = c2 > gate_each
        in_fit = np.zeros(len(d_idx), bool)
        in_fit[sub] = True
        if np.any(bad) and not np.any(bad & in_fit) and np.sum(~bad) >= min_matches:
            # The failing matches took no part in the fit, so the pose stands without them: test the rest.
            d_idx, c_idx, c2, in_fit = d_idx[~bad], c_idx[~bad], c2[~bad], in_fit[~bad]
        total = float(np.sum(c2))
        gate_total = chi2.ppf(1.0 - params.alpha, 5 * len(d_idx) - 6)
        # Solving again from more of the matches is the remedy of a pose that is consistent but too uncertain,
        # or that passes every match but not their sum; once.
        can_widen = len(d_idx) > len(sub) and m_fit < 5 * params.max_pose_craters
        if np.all(c2 <= gate_each) and total <= gate_total:
            # Consistent is not enough: a weak geometry fits the ellipses with a loose pose; the pose's own
            # covariance must bound its error (the gates sit 5 sigma inside a 1 deg / 3 % wrong pose).
            rng = float(np.linalg.norm(pose.position - cat.centers[c_idx].mean(axis=0)))
            sig_p = float(np.sqrt(max(np.linalg.eigvalsh(P[:3, :3]).max(), 0.0)))
            sig_a = math.degrees(math.sqrt(max(np.linalg.eigvalsh(P[3:, 3:]).max(), 0.0)))
            if pose.covariance is None or sig_p > params.max_position_sigma_frac * rng \
                    or sig_a > params.max_attitude_sigma_deg:
                if can_widen:
                    # More consistent matches than the fit used: solve from more of them and test again.
                    m_fit = 5 * params.max_pose_craters
                    initial = (pose.R, pose.t)
                    reason = f"pose too uncertain from {len(sub)} of {len(d_idx)} matches"
                    continue
                return None, d_idx, c_idx, None, (
                    f"pose too uncertain from {len(d_idx)} consistent matches: position sigma {sig_p:.0f} m "
                    f"({100 * sig_p / rng:.2f} % of range, limit {100 * params.max_position_sigma_frac:.2f} %), "
                    f"attitude sigma {sig_a:.2f} deg (limit {params.max_attitude_sigma_deg:.2f})")
            # A match outside the fit has its deleted residual already, against this pose, where the fit took the
            # well-spread subset that the deleted-residual test takes of the others (farthest-point sampling
            # chooses the same without it).
            unfitted = ~in_fit if m_fit == params.max_pose_craters else np.zeros(len(d_idx), bool)
            if len(d_idx) > len(sub):
                pose, c2 = _refine_verified(det, sig, cat, K, d_idx, c_idx, pose, c2, params, gate_each, gate_total)
            pulled = _pulled_matches(det, sig, cat, K, d_idx, c_idx, pose, c2, params, gate_each, unfitted)
            if np.any(pulled):
                d_idx, c_idx = d_idx[~pulled], c_idx[~pulled]
                initial = (pose.R, pose.t)
                reason = f"{int(pulled.sum())} of the matches fit only the pose they pulled"
                continue
            return pose, d_idx, c_idx, c2, f"verified {len(d_idx)} matches, chi2 {float(np.sum(c2)):.1f} <= {gate_total:.1f}"
        reason = (f"chi-square test failed: worst ellipse {float(np.max(c2)):.1f} (gate {gate_each:.1f}), "
                  f"sum {total:.1f} (gate {gate_total:.1f}) over {len(d_idx)} matches")
        if can_widen and np.all(c2 <= gate_each):
            # Every match passes but the sum does not: a pose from a few of many matches predicts the rest
            # less well than its linearised covariance says. Solve from more of them and test again.
            m_fit = 5 * params.max_pose_craters
            initial = (pose.R, pose.t)
            continue
        # Drop every failing match (or the worst, if the sum alone failed) and solve again.
        drop = c2 > gate_each if np.any(c2 > gate_each) else c2 == np.max(c2)
        d_idx, c_idx = d_idx[~drop], c_idx[~drop]
        initial = (pose.R, pose.t)
    if len(d_idx) < min_matches:
        reason += f"; fewer than {min_matches} matches left"
    return None, d_idx, c_idx, None, reason


def _gated_pairs(det: Detections, sig, E: np.ndarray, gate: float, shift=(0.0, 0.0), tree: cKDTree | None = None):
    """Detection/prediction pairs (di, cj, chi2) within the per-ellipse chi-square gate; predictions
    optionally shifted in the image (for the chance-match test). ``tree``: a k-d tree of the unshifted
    predicted centres ``E[:, :2]``, where the caller reuses one."""
    pred = E.copy()
    pred[:, :2] += shift
    reach = math.sqrt(gate) * np.max(sig[:, :2], axis=1)
    tree = cKDTree(E[:, :2]) if tree is None else tree
    # Shifting the predictions by s is querying the detections shifted by -s.
    near = tree.query_ball_point(det.ellipses[:, :2] - np.asarray(shift), reach)
    di = np.repeat(np.arange(len(det)), [len(v) for v in near])
    cj = np.fromiter((j for v in near for j in v), dtype=int, count=len(di))
    if len(di) == 0:
        return di, cj, np.zeros(0)
    c2 = ellipse_chi2(det.ellipses[di], pred[cj], sig[di])
    ok = c2 <= gate
    return di[ok], cj[ok], c2[ok]


def _predicted_in_image(det: Detections, index: CatalogueIndex, K, R, t, params):
    """Catalogue rows and predicted ellipses of the rims that a detector could report in this image."""
    size = _image_size(K, params)
    rows = _in_view(index, K, R, t, size)
    E, ok = _predict(index.catalogue, rows, K, R, t)
    w, h = size
    E0 = np.nan_to_num(E)
    ok &= (E0[:, 2] >= 0.5 * float(det.ellipses[:, 2].min())) & (E0[:, 0] >= 0) & (E0[:, 0] <= w - 1) \
        & (E0[:, 1] >= 0) & (E0[:, 1] <= h - 1)
    return rows[ok], E[ok]


def _chance_level(det: Detections, sig, E: np.ndarray, gate: float, seed: int, n_shifts: int = 8) -> float:
    """Expected number of detections that some predicted rim explains by chance (a null test).

    The predictions are shifted across the image by offsets far beyond any gate and the gated
    detections counted; in a dense field (many rims, many detections) a wrong pose explains several
    detections by coincidence, which the number of matches must clearly exceed.
    """
    rng = np.random.default_rng(seed)
    scale = 4.0 * float(np.median(det.ellipses[:, 2])) + 20.0
    counts = []
    tree = cKDTree(E[:, :2])
    for _ in range(n_shifts):
        ang = rng.uniform(0, 2 * np.pi)
        shift = rng.uniform(1.0, 3.0) * scale * np.array([math.cos(ang), math.sin(ang)])
        di, _, _ = _gated_pairs(det, sig, E, gate, shift, tree)
        counts.append(len(np.unique(di)))
    return float(np.mean(counts))


#: The cost of a pair that is not one (any real pair costs less).
_NO_PAIR = 1e9


def _one_to_one(di: np.ndarray, cj: np.ndarray, cost: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pairs ``(di, cj)`` assigned one to one (rows ``shape[0]``, columns ``shape[1]``): as many as can be, of
    least total ``cost`` (``scipy.optimize.linear_sum_assignment``); ``(d, c, cost)`` of those kept."""
    full = np.full(shape, _NO_PAIR)
    full[di, cj] = cost
    d, c = linear_sum_assignment(full)
    keep = full[d, c] < _NO_PAIR
    return d[keep], c[keep], full[d[keep], c[keep]]


def _final_matches(det: Detections, sig, rows: np.ndarray, E: np.ndarray, params, d_idx, c_idx):
    """Re-assign all detections at the verified pose (its predicted rims ``rows``, ``E``): one-to-one by
    ellipse chi-square within the per-ellipse gate. Resolves near-coincident catalogue rims by their full
    ellipses and adds matches that the centre gates missed; keeps the verified set if it were to shrink."""
    if len(rows) == 0:
        return d_idx, c_idx, None
    gate = chi2.ppf(1.0 - params.alpha_each, 5)
    di, cj, c2 = _gated_pairs(det, sig, E, gate)
    if len(di) == 0:
        return d_idx, c_idx, None
    di, ci, c2 = _one_to_one(di, cj, c2, (len(det), len(rows)))
    if len(di) < len(d_idx):
        return d_idx, c_idx, None
    return di, rows[ci], c2


def _success(det, sig, index, K, pose, params, d_idx, c_idx, c2, reason, mode, seed=0, evidence=None) -> Identification:
    """Final matches at the verified pose, then the chance and negative-evidence guards. ``evidence``: the
    detections that ``min_score`` kept out of matching, which still show where rims are."""
    rows, E = _predicted_in_image(det, index, K, pose.R, pose.t, params)
    d2, c2_idx, x2 = _final_matches(det, sig, rows, E, params, d_idx, c_idx)
    if x2 is not None:
        d_idx, c_idx, c2 = d2, c2_idx, x2
    lam = _chance_level(det, sig, E, chi2.ppf(1.0 - params.alpha_each, 5), seed) if len(rows) else 0.0
    p_chance = float(poisson.sf(len(d_idx) - 1, max(lam, 1e-12)))
    if p_chance > params.chance_alpha:
        return _failure("verification_failed", f"{len(d_idx)} matches are not significant: {lam:.1f} expected by "
                        f"chance in this field (p = {p_chance:.1e} > {params.chance_alpha:.0e})", mode)
    # Negative evidence: a pose in the wrong place (or a mirror-like twin of the right one) predicts
    # large rims where the detector found none; the right pose has most large rims detected.
    big = E[:, 2] >= max(params.big_rim_px, 2.0 * float(det.ellipses[:, 2].min())) if len(rows) else np.zeros(0, bool)
    if big.sum() >= 5:
        seen = np.isin(rows[big], c_idx)
        if evidence is not None and len(evidence):
            # One rim per detection: a loose detection must not vouch for many.
            unseen = np.flatnonzero(~seen)
            gate = chi2.ppf(1.0 - params.alpha_each, 5)
            pairs = _gated_pairs(evidence, _effective_sigma(evidence, params.sigma_floor_px), E[big][unseen], gate)
            seen[unseen[_one_to_one(*pairs, (len(evidence), len(unseen)))[1]]] = True
        found = seen.mean()
        if found < params.min_big_rim_fraction:
            return _failure("verification_failed", f"only {100 * found:.0f} % of the {int(big.sum())} large rims predicted "
                            f"in view are detected (need {100 * params.min_big_rim_fraction:.0f} %)", mode)
    reason += f"; {lam:.1f} matches expected by chance"
    order = np.argsort(d_idx)
    d_idx, c_idx, c2 = d_idx[order], c_idx[order], c2[order]
    return Identification(d_idx, c_idx, index.catalogue.ids[c_idx], pose, "ok", reason, c2, mode)


# --------------------------------------------------------------------------------------- prior mode

#: Gated pairs per gated detection up to which prior mode verifies the one-to-one assignment of all of them
#: first (:func:`_identify_prior`): 1.2 on bench_identify's synthetic frames (35 ms a frame that way, 45 ms
#: the other), 8.4 on a rendered descent frame at a prior of 50 m and 1 deg (66 ms the other way, 91 ms this).
PRIOR_UNAMBIGUOUS_PAIRS = 2.0


def _prior_parts(prior):
    if isinstance(prior, PosePrior):
        return prior.R_cw, prior.t_cw, prior.covariance
    if isinstance(prior, PoseEstimate) or (hasattr(prior, "R") and hasattr(prior, "t")):
        R, t, cov = prior.R, prior.t, getattr(prior, "covariance", None)
    else:
        try:
            R, t, cov = prior
        except (TypeError, ValueError):
            raise ValueError("prior: expected a PosePrior, a PoseEstimate or a tuple (R_cw, t_cw, covariance 6x6)") from None
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise ValueError("prior: expected a finite 3x3 R_cw and 3-vector t_cw")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:  # a reflection is no attitude
        raise ValueError("prior: expected R_cw to be a rotation matrix (orthonormal, determinant +1)")
    if cov is None:
        raise ValueError("prior: expected a 6x6 covariance (position m, rotation rad), got None")
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (6, 6) or not np.all(np.isfinite(cov)) or np.any(np.linalg.eigvalsh(0.5 * (cov + cov.T)) < -1e-9):
        raise ValueError("prior: expected a finite, positive semi-definite 6x6 covariance")
    # Symmetric but for rounding: a matrix that is not is no covariance, not one to symmetrise.
    if np.abs(cov - cov.T).max() > 1e-9 * max(np.abs(cov).max(), 1e-300):
        raise ValueError("prior: expected a symmetric 6x6 covariance, got an asymmetric one")
    return R, t, 0.5 * (cov + cov.T)


def _prior_predictions(index, K, R, t, P, params):
    """The rims predicted in the image at the pose (R, t) of covariance P: ``(rows, E, S, reason)`` with their
    catalogue rows, ellipses (n, 5) and the covariances (n, 4, 4) of centre and axes; None (and ``reason``
    says why) where there are none."""
    size = _image_size(K, params)
    rows = _in_view(index, K, R, t, size)
    if len(rows) == 0:
        return None, None, None, "no catalogue crater lies in view of the prior pose"
    E0, S_all, ok = _predict_with_cov(index.catalogue, rows, K, R, t, P)
    w, h = size
    ok &= (E0[:, 0] >= -E0[:, 2]) & (E0[:, 0] <= w - 1 + E0[:, 2]) & (E0[:, 1] >= -E0[:, 2]) & (E0[:, 1] <= h - 1 + E0[:, 2])
    if not np.any(ok):
        return None, None, None, "no catalogue rim projects into the image at the prior pose"
    return rows[ok], E0[ok], S_all[ok][:, :4, :4], ""


def _prior_gated(det, sig, predictions, params, min_semi_major: float = 0.0):
    """The detection/catalogue pairs among ``predictions`` (:func:`_prior_predictions`) that pass the prior's
    gate: every rim of semi-major axis >= ``min_semi_major`` (and half the smallest detection), gated by the 4-D
    chi-square of centre and axes against detection plus prediction covariance. ``(di, rows, E0, cj, reason)``:
    detection indices, the rims' catalogue rows and predicted ellipses, and the pairs' rim indices; None (and
    ``reason`` says why) where there are none."""
    rows, E0, S_pred, reason = predictions
    if rows is None:
        return None, None, None, None, reason
    # Drop rims below half the smallest detection: no detector reports them, and they are most rims.
    ok = E0[:, 2] >= max(0.5 * float(det.ellipses[:, 2].min()), min_semi_major)
    rows, E0, S_pred = rows[ok], E0[ok], S_pred[ok]
    if len(rows) == 0:
        return None, None, None, None, "no detectable catalogue rim projects into the image at the prior pose"
    m = det.ellipses
    gate = chi2.ppf(1.0 - params.prior_alpha, 4)
    # Candidate pairs by centre distance first (the gate's centre extent), then the full 4-D test.
    reach = np.sqrt(gate * (S_pred[:, 0, 0] + S_pred[:, 1, 1] + float(np.max(sig[:, :2] ** 2)) * 2))
    near = cKDTree(E0[:, :2]).sparse_distance_matrix(cKDTree(m[:, :2]), float(reach.max()), output_type="ndarray")
    near = near[near["v"] <= reach[near["i"]]]
    near = near[np.lexsort((near["j"], near["i"]))]  # by rim, then detection: the offset vote's ties fall alike
    cj, di = near["i"].astype(int), near["j"].astype(int)
    if len(di) == 0:
        return None, None, None, None, "no detection falls within the prior's predicted rims"
    # Both axis readings of a detection, each with its own axes' sigmas (as ellipse_chi2); the closer one counts.
    q = np.full(len(di), np.inf)
    for perm in ([0, 1, 2, 3], [0, 1, 3, 2]):
        S = S_pred[cj] + np.eye(4) * (sig[di][:, perm] ** 2)[:, None, :]
        dlt = m[di][:, perm] - E0[cj, :4]
        q = np.minimum(q, np.einsum("ni,nij,nj->n", dlt, np.linalg.inv(S), dlt))
    keep = q <= gate
    if not np.any(keep):
        return None, None, None, None, "no detection falls within the prior's predicted rims"
    return di[keep], rows, E0, cj[keep], ""


#: The image motion that a prior's error gives the predicted rims (:func:`_common_motion`): at most this scale
#: either way (an altitude a third off) and this roll (rad); each pair's rim sizes agree with its scale within this
#: factor (the detector's rims are a few % large on average, single ones up to a fifth off). Of this many pairs of
#: pairs drawn, the first this many plausible ones are tried, each first on this many of the pairs, the best this
#: many then on all.
PRIOR_MOTION_MAX_SCALE = 1.5
PRIOR_MOTION_MAX_ROLL = 0.35
PRIOR_MOTION_SIZE_FACTOR = 1.2
PRIOR_MOTION_DRAWN = 50_000
PRIOR_MOTION_HYPOTHESES = 4000
PRIOR_MOTION_PROBE = 300
PRIOR_MOTION_FINALISTS = 20


def _prior_assigned(det, gated, params, common_motion: bool = False):
    """The pairs of :func:`_prior_gated` assigned one to one by Gaussian angle, with ``common_motion`` only those
    that the image motion most of them agree on carries onto their detections (:func:`_common_motion`):
    ``(d_idx, c_idx)``, detection indices and catalogue rows."""
    di, rows, E0, cj, _ = gated
    m = det.ellipses
    if common_motion:
        near = _common_motion(E0[cj, 0] + 1j * E0[cj, 1], m[di, 0] + 1j * m[di, 1], np.log(m[di, 2] / E0[cj, 2]),
                              di, cj, 2.0 * (params.gate_px + params.gate_rel * E0[cj, 2]))
        di, cj = di[near], cj[near]
    di, ci, _ = _one_to_one(di, cj, _gaussian_angle(m[di], E0[cj]), (len(m), len(rows)))
    return di, rows[ci]


def _common_motion(src: np.ndarray, dst: np.ndarray, log_size_ratio: np.ndarray, di: np.ndarray, cj: np.ndarray,
                   radius: np.ndarray) -> np.ndarray:
    """Which candidate matches (n pairs of a detection ``di`` and a rim ``cj``) the image motion that most of them
    agree on carries from the rims' predicted centres ``src`` onto the detections' ``dst`` (both complex, x + iy)
    within ``radius`` (px): (n,) booleans.

    A prior's error moves the predicted rims nearly together: a shift where its position or tilt is off, and a
    scale and a roll about the image where its altitude or yaw is (at 500 m, a prior 50 m off in altitude scales
    the image by a tenth: 40 px at the image's edge). The right pairs therefore share one similarity of the image,
    and their rims' sizes (``log_size_ratio``, detected over predicted semi-major axis) its scale; the wrong ones
    scatter. Two pairs of distinct detections and rims, far enough apart to tell a scale and a roll, give one
    (RANSAC [3]_ over two pairs at a time: every two up to :data:`PRIOR_MOTION_DRAWN`, a seeded sample beyond),
    kept where it is plausible and both pairs' sizes agree with it (:data:`PRIOR_MOTION_SIZE_FACTOR`). Each is
    counted on :data:`PRIOR_MOTION_PROBE` of the pairs, the best :data:`PRIOR_MOTION_FINALISTS` on all, and the one
    that carries the most wins. It is refitted as an affine map to the pairs it carries and counted again while
    that carries more (locally optimised RANSAC [5]_: a tilted camera's motion is not quite a similarity).
    """
    n = len(src)
    tol = math.log(PRIOR_MOTION_SIZE_FACTOR)
    rng = np.random.default_rng(0)
    if n * (n - 1) // 2 <= PRIOR_MOTION_DRAWN:
        p, q = np.triu_indices(n, 1)
    else:
        p, q = rng.integers(0, n, (2, PRIOR_MOTION_DRAWN))
    apart = (di[p] != di[q]) & (cj[p] != cj[q]) & (np.abs(src[q] - src[p]) > 2.0 * (radius[p] + radius[q]))
    p, q = p[apart], q[apart]
    z = (dst[q] - dst[p]) / (src[q] - src[p])  # scale and roll, as one complex factor
    with np.errstate(divide="ignore"):  # two detections at one place: no motion
        log_scale = np.log(np.abs(z))
    plausible = (np.abs(log_scale) <= math.log(PRIOR_MOTION_MAX_SCALE)) \
        & (np.abs(np.angle(z)) <= PRIOR_MOTION_MAX_ROLL) \
        & (np.abs(log_scale - log_size_ratio[p]) <= tol) & (np.abs(log_scale - log_size_ratio[q]) <= tol)
    keep = np.flatnonzero(plausible)[:PRIOR_MOTION_HYPOTHESES]
    p, z, log_scale = p[keep], z[keep], log_scale[keep]
    if len(p) == 0:
        return np.zeros(n, bool)

    def carried(moved, scale, k):
        """Which pairs ``k`` the motion putting their rims at ``moved`` with ``scale`` (log) carries."""
        return (np.abs(moved - dst[k]) <= radius[k]) & (np.abs(scale - log_size_ratio[k]) <= tol)

    def similarity(h, k):
        """(len(h), len(k)) booleans: which pairs k motion h carries."""
        return carried(z[h, None] * (src[None, k] - src[p[h], None]) + dst[p[h], None], log_scale[h, None], k)

    probe = np.arange(n) if n <= PRIOR_MOTION_PROBE else rng.choice(n, PRIOR_MOTION_PROBE, replace=False)
    finalists = np.argsort(-similarity(np.arange(len(p)), probe).sum(axis=1), kind="stable")[:PRIOR_MOTION_FINALISTS]
    every = similarity(finalists, np.arange(n))
    best = every[int(np.argmax(every.sum(axis=1)))]
    while best.sum() >= 3:
        # dst = a src + b conj(src) + c: an affine map of the image, in complex form.
        a, b, c = np.linalg.lstsq(np.c_[src[best], np.conj(src[best]), np.ones(best.sum())], dst[best], rcond=None)[0]
        if not abs(a) > 0:  # pairs on one line: no map to refit
            break
        again = carried(a * src + b * np.conj(src) + c, math.log(abs(a)), np.arange(n))
        if again.sum() <= best.sum():
            break
        best = again
    return best


def _prior_pairs(det, sig, predictions, params, min_semi_major: float = 0.0):
    """:func:`_prior_gated` and :func:`_prior_assigned` in one: ``(d_idx, c_idx, reason)``, the indices None (and
    ``reason`` saying why) where no pair passes the gate."""
    gated = _prior_gated(det, sig, predictions, params, min_semi_major)
    if gated[0] is None:
        return None, None, gated[-1]
    return (*_prior_assigned(det, gated, params), "")


def _identify_prior(det, sig, index, K, prior, params, evidence=None):
    """Matches at the prior pose, verified: all the gated pairs assigned one to one, and the pairs that agree on
    one image motion, in the order that suits the gate's ambiguity; then coarse to fine, where both fail.

    A loose prior gates each small rim with several detections (small craters are dense), and a pose solved
    from such pairs can settle on a few consistent wrong ones, which the guards then refuse. Where the
    detections hold many rims the map does not (a rendered frame's small and degraded craters), most gated
    pairs are wrong. But a prior's error moves all predicted rims by nearly the same image motion
    (:func:`_common_motion`): the pairs that the motion most pairs agree on carries are mostly right, and the pose
    from their centres (:func:`_centre_pose`) is grown as a lost-in-space hypothesis is (:func:`_grow_converged`)
    and verified the same way. Where the gated detections have at most :data:`PRIOR_UNAMBIGUOUS_PAIRS` pairs
    each, the one-to-one assignment of all of them is tried first: it is nearly unique, and its verification the
    quicker. Where both fail, the pairs of rims of at least ``params.big_rim_px`` (and twice the smallest
    detection) are verified alone: the large rims are few and distinct, and all rims are matched again at the
    pose they give, whose covariance is far tighter than the prior's.
    """
    R, t, P = _prior_parts(prior)
    if len(det) < params.min_matches_prior:
        return _failure("too_few_detections", f"{len(det)} detections, fewer than {params.min_matches_prior}",
                        "prior")
    predicted = _prior_predictions(index, K, R, t, P, params)
    gated = _prior_gated(det, sig, predicted, params)
    if gated[0] is None:
        return _failure("no_hypothesis", gated[-1], "prior")
    unambiguous = len(gated[0]) <= PRIOR_UNAMBIGUOUS_PAIRS * len(np.unique(gated[0]))
    if not unambiguous:
        grown = _grown_prior(det, sig, index, K, gated, params, evidence, (R, t, P))
        if grown is not None and grown.ok:
            return grown
    # Checked after the motion-agreeing pairs, which are a subset of these: where these are too few, so were they.
    d_idx, c_idx = _prior_assigned(det, gated, params)
    if len(d_idx) < params.min_matches_prior:
        return _failure("too_few_detections", f"{len(d_idx)} detections pass the prior gate, fewer than "
                        f"{params.min_matches_prior}", "prior")
    result = _verified_prior(det, sig, index, K, d_idx, c_idx, (R, t), params, evidence, (R, t, P))
    if result.ok:
        return result
    if unambiguous:
        grown = _grown_prior(det, sig, index, K, gated, params, evidence, (R, t, P))
        if grown is not None and grown.ok:
            return grown
    fine = _coarse_to_fine_prior(det, sig, index, K, (R, t, P), predicted, len(d_idx), params, evidence)
    return fine if fine is not None and fine.ok else result


def _grown_prior(det, sig, index, K, gated, params, evidence, prior):
    """The pairs that pass the prior's gate (:func:`_prior_gated`) and agree on one image motion, posed from their
    centres, grown and verified (:func:`_identify_prior`); None where there are too few or no pose."""
    d_idx, c_idx = _prior_assigned(det, gated, params, common_motion=True)
    if len(d_idx) < params.min_matches_prior:
        return None
    rt = _centre_pose(det, index.catalogue, K, d_idx, c_idx, params.gate_px)
    if rt is None:
        return None
    d_g, c_g, rt = _grow_converged(det, index, K, *rt, _image_size(K, params), params,
                                   cKDTree(det.ellipses[:, :2]))
    if len(d_g) < params.min_matches_prior:
        return None
    return _verified_prior(det, sig, index, K, d_g, c_g, rt, params, evidence, prior)


def _coarse_to_fine_prior(det, sig, index, K, prior, predicted, n_pairs, params, evidence):
    """The large rims' pairs among those ``predicted`` at the ``prior`` pose (R, t, P) verified alone, then all rims
    matched at the pose they give (:func:`_identify_prior`); None where there are too few or no fewer than all
    ``n_pairs``."""
    big = max(params.big_rim_px, 2.0 * float(det.ellipses[:, 2].min()))
    d_b, c_b, _ = _prior_pairs(det, sig, predicted, params, min_semi_major=big)
    if d_b is None or not params.min_matches_prior <= len(d_b) < n_pairs:
        return None
    coarse = _verify(det, sig, index, K, d_b, c_b, params, initial=prior[:2], min_matches=params.min_matches_prior)[0]
    if coarse is None or coarse.covariance is None:
        return None
    d_f, c_f, _ = _prior_pairs(det, sig, _prior_predictions(index, K, coarse.R, coarse.t, coarse.covariance, params),
                               params)
    if d_f is None or len(d_f) < params.min_matches_prior:
        return None
    return _verified_prior(det, sig, index, K, d_f, c_f, (coarse.R, coarse.t), params, evidence, prior)


def prior_distance(pose: PoseEstimate, prior) -> float:
    """Squared Mahalanobis distance of a pose estimate from its prior (a :class:`PosePrior`, a pose estimate or
    ``(R_cw, t_cw, covariance)``, as :func:`identify` takes it): position and rotation differences
    (``R = exp([w]_x) R_prior``) against the sum of both covariances (6 dof).

    A set of matches can be consistent in the image yet pose the camera where its prior says it is not: where
    the detectors' sigmas are too small, the trade of position against attitude that the image barely tells
    apart (in one render of the descent scene's 7000 m frame: 216 m against 1.7 deg, with a covariance of 20 m,
    7 sigma from its prior).
    """
    R_p, t_p, P = _prior_parts(prior)
    w = Rotation.from_matrix(pose.R @ R_p.T).as_rotvec()
    delta = np.concatenate([pose.position + R_p.T @ t_p, w])
    S = P + (pose.covariance if pose.covariance is not None else 0.0)
    x = np.linalg.lstsq(S, delta, rcond=None)[0]
    # A difference along a direction the covariances leave no variance in is infinitely far, not ignored.
    if np.linalg.norm(S @ x - delta) > 1e-6 * np.linalg.norm(delta):
        return math.inf
    return float(delta @ x)


def _verified_prior(det, sig, index, K, d_idx, c_idx, initial, params, evidence, prior) -> Identification:
    """Verify prior mode's matches, grow them from the pose they give as a lost-in-space hypothesis is grown,
    and check the pose against its prior.

    A few consistent matches, in one part of the image, can pose the camera off along the trade of position
    against attitude that they barely tell apart, yet pass the chi-square test: in another render of that
    7000 m frame (:func:`prior_distance`), 11 matches (23 at the pose) put it 178 m and 1.4 deg off, inside its
    prior of 30 m and 0.3 deg drawn 64 m off. Grown from that pose (:func:`_grow_converged`), the matches reach
    across the frame: 81 of them, 5.5 m off.
    """
    pose, d_idx, c_idx, c2, reason = _verify(det, sig, index, K, d_idx, c_idx, params, initial=initial,
                                              min_matches=params.min_matches_prior)
    if pose is None:
        return _failure("verification_failed", reason, "prior")
    d_g, c_g, rt = _grow_converged(det, index, K, pose.R, pose.t, _image_size(K, params), params,
                                   cKDTree(det.ellipses[:, :2]))
    if len(d_g) > len(d_idx):
        grown = _verify(det, sig, index, K, d_g, c_g, params, initial=rt, min_matches=params.min_matches_prior)
        if grown[0] is not None and len(grown[1]) > len(d_idx):
            pose, d_idx, c_idx, c2, reason = grown
    d2, gate = prior_distance(pose, prior), chi2.ppf(1.0 - params.prior_alpha, 6)
    if d2 > gate:
        return _failure("verification_failed", f"the pose from {len(d_idx)} matches lies outside its prior: "
                        f"chi-square {d2:.1f} > {gate:.1f} (6 dof)", "prior")
    return _success(det, sig, index, K, pose, params, d_idx, c_idx, c2, reason, "prior", evidence=evidence)


# ---------------------------------------------------------------------------------- lost in space


def _image_triads(e: np.ndarray, k: int) -> np.ndarray:
    """Triads of detections: each with pairs of its k nearest detections at least as large."""
    n = len(e)
    if n < 3:
        return np.zeros((0, 3), dtype=int)
    d = np.hypot(e[:, None, 0] - e[None, :, 0], e[:, None, 1] - e[None, :, 1])
    larger = (e[None, :, 2] >= e[:, None, 2]) & ~np.eye(n, dtype=bool)
    d = np.where(larger, d, np.inf)
    order = np.argsort(d, axis=1)[:, :k]
    valid = np.take_along_axis(d, order, 1) < np.inf
    nbr = np.where(valid, order, -1)
    return _triads_from_neighbours(nbr)


def _project_centres(points_w: np.ndarray, K, R, t) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions (N, 2) of world points through K, R, t and their depths (N,) along the optical axis;
    points at or behind the camera get non-finite or meaningless positions (check depth > 0)."""
    c = points_w @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        return (c @ K.T)[:, :2] / c[:, 2:3], c[:, 2]


def _grow(det: Detections, index: CatalogueIndex, K, R, t, size, params, det_tree: cKDTree):
    """Detections explained by pose (R, t): one-to-one nearest predicted centres within the gate."""
    cat = index.catalogue
    rows = _in_view(index, K, R, t, size)
    if len(rows) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    uv, z = _project_centres(cat.centers[rows], K, R, t)
    front = z > 0
    rows, uv, z = rows[front], uv[front], z[front]
    a_pred = 0.5 * (K[0, 0] + K[1, 1]) * cat.radii[rows] / z
    w, h = size
    vis = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1) \
        & (a_pred >= 0.4 * float(det.ellipses[:, 2].min()))
    rows, uv, a_pred = rows[vis], uv[vis], a_pred[vis]
    if len(rows) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    gate = params.gate_px + params.gate_rel * a_pred
    dist, j = det_tree.query(uv, k=1, distance_upper_bound=float(gate.max()))
    ok = np.isfinite(dist) & (dist <= gate)
    ok[ok] &= np.abs(np.log(det.ellipses[j[ok], 2] / a_pred[ok])) < math.log(1.35)
    d_idx, c_idx, dist = j[ok], rows[ok], dist[ok]
    # One-to-one: a detection claimed by several predictions keeps the nearest.
    order = np.argsort(dist)
    _, first = np.unique(d_idx[order], return_index=True)
    sel = order[first]
    return d_idx[sel], c_idx[sel]


def _robust_centre_pose(det: Detections, cat: Catalogue, K, d_idx, c_idx, threshold_px: float):
    """Pose (R, t) from matched centres that a few wrong matches cannot drag, or None.

    RANSAC over the centres [3]_ (OpenCV's, deterministic), refitted on its inliers by least squares
    (:func:`craternav.nav.pose.solve_pnp_centres`). Centres in one part of a near-nadir view of a flat site
    barely tell a tilt from a shift of the camera (on a rendered 2000 m frame, a pose 10 deg and 370 m off
    fitted 15 matched centres to 2.3 px RMS), so a least-squares fit with two wrong matches among twenty can
    sit that far off, and growing from it only collects more matches near the first ones; the robust pose
    from the same matches was 1 deg off and grew to the whole frame. The minimal samples are posed by AP3P,
    which checks each of its solutions against a fourth centre: with SQPnP's, OpenCV 5.1's RANSAC found no
    consensus within 4 px among 16 right centres of a synthetic nadir view from 3000 m, all of which the
    least-squares pose fits within 2 px.
    """
    obj = np.ascontiguousarray(cat.centers[c_idx], dtype=np.float64)
    img = np.ascontiguousarray(det.ellipses[d_idx, :2], dtype=np.float64)
    try:
        ok, _, _, inliers = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=100,
                                               reprojectionError=float(threshold_px), confidence=0.99,
                                               flags=cv2.SOLVEPNP_AP3P)
    except cv2.error:
        return None
    if not ok or inliers is None or len(inliers) < 4:
        return None
    keep = inliers.reshape(-1)
    try:
        pnp = solve_pnp_centres(det.ellipses[d_idx[keep]], cat.subset(c_idx[keep]), K)
    except ValueError:
        return None
    return pnp.R, pnp.t


def _centre_pose(det: Detections, cat: Catalogue, K, d_idx, c_idx, gate_px: float):
    """Pose (R, t) from matched centres: the least-squares one, or the robust one (:func:`_robust_centre_pose`)
    where that leaves a match farther than ``gate_px`` from its rim and RANSAC finds one; None where least squares
    finds none.

    A wrong match the least-squares pose cannot explain may be dragging it. A clean set, the common case, skips
    RANSAC: the least-squares pose is then the better one.
    """
    try:
        pnp = solve_pnp_centres(det.ellipses[d_idx], cat.subset(c_idx), K)
    except ValueError:
        return None
    rt = (pnp.R, pnp.t)
    if len(d_idx) >= 5 and np.max(_centre_residuals(det, cat, K, rt, d_idx, c_idx)) > gate_px:
        robust = _robust_centre_pose(det, cat, K, d_idx, c_idx, gate_px)
        if robust is not None:
            rt = robust
    return rt


def _centre_residuals(det: Detections, cat: Catalogue, K, rt, d_idx, c_idx) -> np.ndarray:
    """Distances (px) between the detected centres and the matched rim centres projected with rt = (R, t)."""
    uv, z = _project_centres(cat.centers[c_idx], K, *rt)
    r = np.hypot(*(uv - det.ellipses[d_idx, :2]).T)
    return np.where(np.isfinite(r) & (z > 0), r, np.inf)


def _grow_converged(det, index, K, R, t, size, params, det_tree, rounds: int = 4):
    """Grow a hypothesis from pose (R, t), re-pose from what it explains and grow again until the explained
    set stops growing: returns (d_idx, c_idx, (R, t)), the largest set and the pose it was grown from.

    The triad's own pose is a weak baseline, and so is a least-squares pose of a first, local set that
    holds a wrong match or two; from five matches on the re-pose is robust (:func:`_robust_centre_pose`),
    so that the right hypothesis reaches the whole frame instead of settling on a tilted twin of the pose
    that explains one corner of it.
    """
    cat = index.catalogue
    d_idx, c_idx = _grow(det, index, K, R, t, size, params, det_tree)
    best = (d_idx, c_idx, (R, t))
    for _ in range(rounds):
        if len(d_idx) < 4:
            break
        rt = _centre_pose(det, cat, K, d_idx, c_idx, params.gate_px)
        if rt is None:
            break
        d_idx, c_idx = _grow(det, index, K, rt[0], rt[1], size, params, det_tree)
        if len(d_idx) <= len(best[0]):
            break
        best = (d_idx, c_idx, rt)
    return best


def _local_support(det: Detections, index: CatalogueIndex, hyp_img, hyp_cat, size, params) -> np.ndarray:
    """Per triad hypothesis, how many detections besides its own three sit where it puts the catalogue
    neighbours of its craters (H,): a cheap geometric check of all hypotheses at once.

    The triad's three centre correspondences fix an affine map from the site plane to the image, exact
    for the triad and close to the projection around it; the neighbours of the triad's craters (the
    craters of similar size nearby, :attr:`CatalogueIndex.neighbours`) are mapped with it, and a
    neighbour counts when a detection of about the predicted size lies within the growth gate. A right
    hypothesis explains several of them, a wrong one only what chance puts there; the invariants' votes
    rank them far less well where the large detections include many false ones (on rendered frames the
    right triads were ranked 150th and beyond by votes, first by this count).
    """
    e = det.ellipses
    cat = index.catalogue
    xy = np.asarray(cat.centers[:, :2], dtype=float)
    r = np.asarray(cat.radii, dtype=float)
    H = len(hyp_img)
    origin = xy[hyp_cat].mean(axis=1)  # (H, 2): site coordinates about each triad, for conditioning
    local = xy[hyp_cat] - origin[:, None, :]
    A = np.concatenate([local, np.ones((H, 3, 1))], axis=2)  # rows (x, y, 1) of the triad's craters
    ok_h = np.abs(np.linalg.det(A)) > 1e-9 * np.max(np.abs(local), axis=(1, 2)) ** 2
    A[~ok_h] = np.eye(3)
    M = np.linalg.solve(A, e[hyp_img, :2])  # (H, 3, 2): (u, v) = (x, y, 1) @ M
    scale = np.sqrt(np.abs(np.linalg.det(M[:, :2, :])))  # px per metre
    nb = np.sort(index.neighbours[hyp_cat].reshape(H, -1), axis=1)
    valid = nb >= 0
    valid[:, 1:] &= nb[:, 1:] != nb[:, :-1]
    valid &= np.all(nb[:, :, None] != hyp_cat[:, None, :], axis=2) & ok_h[:, None]
    nbc = np.maximum(nb, 0)
    P = np.einsum("hlx,hxy->hly", xy[nbc] - origin[:, None, :], M[:, :2, :]) + M[:, None, 2, :]
    a_pred = scale[:, None] * r[nbc]
    w, h = size
    with np.errstate(invalid="ignore"):
        valid &= (a_pred >= 0.4 * float(e[:, 2].min())) & (P[..., 0] >= 0) & (P[..., 0] <= w - 1) \
            & (P[..., 1] >= 0) & (P[..., 1] <= h - 1)
    row, col = np.nonzero(valid)
    if len(row) == 0:
        return np.zeros(H, dtype=int)
    a_q = a_pred[row, col]
    gate = params.gate_px + params.gate_rel * a_q
    dist, j = cKDTree(e[:, :2]).query(P[row, col], k=1, distance_upper_bound=float(gate.max()))
    hit = np.isfinite(dist) & (dist <= gate)
    jj = np.minimum(j, len(e) - 1)
    hit &= np.abs(np.log(e[jj, 2] / a_q)) < math.log(1.35)
    hit &= np.all(jj[:, None] != hyp_img[row], axis=1)
    return np.bincount(row[hit], minlength=H)


def _shared_pairs(d1, c1, d2, c2) -> int:
    """Number of (detection, crater) pairs two match sets have in common."""
    return len(set(zip(d1.tolist(), c1.tolist())) & set(zip(d2.tolist(), c2.tolist())))


def _nearest_in_each_order(dist: np.ndarray, order: np.ndarray, params) -> np.ndarray:
    """Which k-d tree neighbours (Q, k) pass the distance and ratio tests (``max_descriptor_distance`` and
    ``nndr``), given the cyclic ``order`` (0-2) of each neighbour's index entry: per query and order, the
    nearest entry against the second nearest of that order.

    A frame's triad in one order against the index's triads in order q is the triad in order -q against
    the index as formed, so this is the test of each order queried on its own. Where the k neighbours
    hold fewer than two of an order, the k-th distance bounds the second from below (infinite when every
    neighbour within the search bound is among them).
    """
    rows = np.arange(len(dist))
    good = np.zeros(dist.shape, bool)
    for q in range(3):
        of_q = (order == q) & np.isfinite(dist)
        first = np.argmax(of_q, axis=1)
        later = of_q.copy()
        later[rows, first] = False
        d1 = dist[rows, first]
        d2 = np.where(later.any(axis=1), dist[rows, np.argmax(later, axis=1)], dist[:, -1])
        ok = of_q.any(axis=1) & (d1 <= params.max_descriptor_distance) & (d1 < params.nndr * d2)
        good[rows[ok], first[ok]] = True
    return good


def _identify_lost(det, sig, index, K, params, seed, evidence=None):
    n = len(det)
    if n < params.min_matches:
        return _failure("too_few_detections", f"{n} detections, fewer than {params.min_matches}", "lost_in_space")
    if len(index) == 0:
        return _failure("no_hypothesis", "the catalogue has no non-collinear crater triads", "lost_in_space")
    # The wider triads include the first search's: the second poses only the hypotheses not yet grown.
    tried = set()
    first = _lost_search(det, sig, index, K, params, seed, evidence, tried)
    wider = params.retry_triad_neighbours
    if first.ok or wider <= params.triad_neighbours:
        return first
    second = _lost_search(det, sig, index, K, replace(params, triad_neighbours=wider), seed, evidence, tried)
    if second.ok:
        return second
    return _failure(first.status, f"{first.reason}; with triads of {wider} neighbours: {second.reason}",
                    "lost_in_space")


def _lost_search(det, sig, index, K, params, seed, evidence=None, tried=None):
    """One hypothesise-and-verify search over the frame's triads. ``tried`` holds the (detections,
    craters) hypotheses already grown, by an earlier search too: they are skipped, and the search adds
    those it grows; each search grows at most ``max_hypotheses``."""
    cat = index.catalogue
    n = len(det)
    rng = np.random.default_rng(seed)
    use = np.argsort(-det.ellipses[:, 2], kind="stable")[: params.max_triad_detections]
    e = det.ellipses[use]
    triads = ordered_triads(e[:, :2], _image_triads(e, params.triad_neighbours), -1.0)
    if len(triads) == 0:
        return _failure("no_hypothesis", "no non-collinear detection triads", "lost_in_space")
    conics = ellipse_to_conic(shrunk_shapes(e, params.descriptor_shape_weight))
    desc = triad_descriptors(conics, triads)
    finite = np.all(np.isfinite(desc), axis=1)
    triads, desc = triads[finite], desc[finite]
    # Neighbours beyond max_descriptor_distance / nndr cannot change either test (a second neighbour
    # that far passes the ratio test whenever the first passes the distance test), so the search stops
    # there: the same matches, found faster where an image triad has no counterpart.
    bound = params.max_descriptor_distance / params.nndr * (1.0 + 1e-9) + 1e-12
    # Four neighbours: room for the nearest triad in all three orders and one more.
    dist, j = index.tree.query(desc, k=4, distance_upper_bound=bound, workers=params.workers)
    good = _nearest_in_each_order(dist, j // len(index), params)
    if not np.any(good):
        return _failure("no_hypothesis", "no triad matched the catalogue index (distance and ratio tests)",
                        "lost_in_space")
    row, col = np.nonzero(good)
    hyp_img = use[triads[row]]
    hyp_cat = index.triads[j[row, col]]
    hyp_dist = dist[row, col]
    # Votes: a correspondence (detection, crater) supported by several triad matches is likelier right.
    pairs = np.stack([hyp_img.ravel(), hyp_cat.ravel()], 1)
    uniq, inv, counts = np.unique(pairs, axis=0, return_inverse=True, return_counts=True)
    votes = counts[inv.reshape(-1)].reshape(-1, 3).sum(axis=1)
    tie = rng.random(len(votes))
    size = _image_size(K, params)

    def ranked():
        # The best voted few first: where the detections are clean they are right, and settle the frame
        # at once. Only if they do not, every hypothesis is checked locally and the rest taken in that order.
        by_votes = np.lexsort((tie, hyp_dist, -votes))
        first = by_votes[: params.vote_first_hypotheses]
        yield from first
        support = _local_support(det, index, hyp_img, hyp_cat, size, params)
        rest = np.ones(len(votes), bool)
        rest[first] = False
        by_support = np.lexsort((tie, hyp_dist, -votes, -support))
        yield from by_support[rest[by_support]]

    tried = set() if tried is None else tried

    def untried():
        for h in ranked():
            key = (tuple(hyp_img[h]), tuple(hyp_cat[h]))
            if key not in tried:
                tried.add(key)
                yield h

    det_tree = cKDTree(det.ellipses[:, :2])
    best = None
    for h in islice(untried(), params.max_hypotheses):
        try:
            pnp = solve_pnp_centres(det.ellipses[hyp_img[h]], cat.subset(hyp_cat[h]), K)
        except ValueError:
            continue
        d_idx, c_idx, pose_rt = _grow_converged(det, index, K, pnp.R, pnp.t, size, params, det_tree)
        # Confirmed: a second hypothesis grew into (mostly) the same large set; one more will not beat it.
        confirmed = best is not None and min(len(d_idx), len(best[0])) >= max(2 * params.min_matches, 0.3 * n) \
            and _shared_pairs(d_idx, c_idx, best[0], best[1]) >= 0.8 * min(len(d_idx), len(best[0]))
        if best is None or len(d_idx) > len(best[0]):
            best = (d_idx, c_idx, pose_rt)
        if len(best[0]) >= max(params.min_matches, 0.6 * n) or confirmed:
            break
    if best is None or len(best[0]) < params.min_matches:
        got = 0 if best is None else len(best[0])
        return _failure("no_hypothesis", f"best hypothesis explains {got} detections, fewer than "
                        f"{params.min_matches}", "lost_in_space")
    d_idx, c_idx, pose_rt = best
    pose, d_idx, c_idx, c2, reason = _verify(det, sig, index, K, d_idx, c_idx, params, initial=pose_rt)
    if pose is None:
        return _failure("verification_failed", reason, "lost_in_space")
    return _success(det, sig, index, K, pose, params, d_idx, c_idx, c2, reason, "lost_in_space", seed, evidence)


# ------------------------------------------------------------------------------------- entry point


def identify(detections: Detections, catalogue, K, prior=None, seed: int = 0, *,
             index: CatalogueIndex | None = None, params: IdentifyParams | None = None,
             **overrides) -> Identification:
    """Match detections to catalogue craters and verify the match by the pose it implies.

    Parameters
    ----------
    detections : Detections
        Image ellipses with their 1-sigma uncertainties.
    catalogue : Catalogue or CatalogueIndex
        The craters; pass a :class:`CatalogueIndex` (or ``index=``) to reuse its k-d trees across frames:
        building one for 10,000 craters takes seconds, a query milliseconds.
    K : array_like, shape (3, 3)
    prior : PosePrior, PoseEstimate or (R_cw, t_cw, covariance), optional
        A pose prior with its 6x6 covariance (position m, then rotation rad, as
        :attr:`PoseEstimate.covariance`). None: lost in space.
    seed : int
        Breaks ties between equally ranked hypotheses.
    index : CatalogueIndex, optional
    params : IdentifyParams, optional
    **overrides
        Fields of :class:`IdentifyParams`, applied over ``params``.

    Returns
    -------
    Identification
        ``pose`` None (and no matches) when verification fails.
    """
    if not isinstance(detections, Detections):
        raise ValueError(f"detections: expected a Detections, got {type(detections).__name__}")
    if isinstance(catalogue, CatalogueIndex):
        index = catalogue
    if index is None:
        index = CatalogueIndex(catalogue)
    elif not isinstance(index, CatalogueIndex):
        raise ValueError(f"index: expected a CatalogueIndex, got {type(index).__name__}")
    K = intrinsic_matrix(K)
    if params is None:
        params = IdentifyParams(**overrides)
    elif overrides:
        params = IdentifyParams(**{**params.__dict__, **overrides})
    if params.min_score > 0:
        keep = detections.score >= params.min_score
        # The doubtful detections take no part in matching, but they still show where rims are: the guard
        # against a pose whose large rims go undetected counts them.
        evidence = detections.subset(np.flatnonzero(~keep))
        result = _identified(detections.subset(np.flatnonzero(keep)), index, K, prior, seed, params, evidence)
        return replace(result, detection_index=np.flatnonzero(keep)[result.detection_index])
    return _identified(detections, index, K, prior, seed, params)


def _identified(det, index, K, prior, seed, params, evidence=None) -> Identification:
    sig = _effective_sigma(det, params.sigma_floor_px)
    if prior is not None:
        result = _identify_prior(det, sig, index, K, prior, params, evidence)
        if result.ok or not params.fallback_lost_in_space:
            return result
        lost = _identify_lost(det, sig, index, K, params, seed, evidence)
        if lost.ok:
            return lost
        return _failure(result.status, f"prior: {result.reason}; lost in space: {lost.reason}", "prior")
    return _identify_lost(det, sig, index, K, params, seed, evidence)
