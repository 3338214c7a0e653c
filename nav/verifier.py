"""The detector's learned stage: crater verification and rim-size correction from rim-candidate features.

The illumination detector fits a rim ellipse to every blob candidate and measures how crater-like it
is (rim cover on the lit and the shadowed side, edge contrast, fit residual and uncertainty, shading
of the interior, size; ``nav.detect.FEATURE_NAMES``). Which combination separates craters from
texture depends on the renderer and the terrain, so the weights are learned from rendered frames with
known rims (``benchmarks/train_detect.py``) and shipped as a small ``.npz`` file read with numpy.

The verifier is ``p = sigmoid(w . phi(z))`` with ``z`` the standardised features and ``phi(z)`` the
constant, linear and all second-order terms, fitted by Newton's method (iteratively reweighted least
squares) with an L2 penalty: deterministic, a few iterations. The fitted rim is the shading edge, the
steepest brightness change; on a degraded crater the rounded crest (the catalogue's rim) lies well
outside it. A ridge regression on the same terms predicts ``log(a_rim / a_fitted)``; its residual
spread is part of the axes' uncertainty. The lit and the shadowed arc lie inside the crest by
different amounts, which moves the fitted centre along the sun: a second ridge regression predicts
that shift. A third predicts the log variance of the centre error that remains, so that the reported
sigmas hold on rendered rims as well as on sharp synthetic ones.

What a rim's edges cannot tell, a rim's whole image can: a separate model (:class:`CentreModel`, shipped
as ``nav/detect_centres.npz`` and trained by ``benchmarks/train_centres.py``) regresses the offset that remains
between each detection's centre and its crater's on the image patch of the rim, sampled in the rim's own frame
along the sun (``nav.centres.centre_inputs``).

Real imagery is not rendered imagery: :func:`recalibrated` adapts a model to another kind of image from
labelled craters (Platt scaling of its logit with a linear correction in the features, and the labels'
rim scale), which ``nav.adapt.adapt_verifier`` prepares from a labelled image.

References
----------
.. [1] C. M. Bishop, "Pattern Recognition and Machine Learning", Springer 2006, sec. 4.3.2-4.3.3
       (logistic regression, iteratively reweighted least squares).
.. [2] J. Platt, "Probabilistic outputs for support vector machines and comparisons to regularized
       likelihood methods", in Advances in Large Margin Classifiers, MIT Press 1999.
"""

from __future__ import annotations

import math
import os
import zipfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .csvfile import atomic_file

MODEL_PATH = Path(__file__).with_name("detect_verifier.npz")
CENTRE_MODEL_PATH = Path(__file__).with_name("detect_centres.npz")


@dataclass(frozen=True, eq=False)
class Verifier:
    """A fitted quadratic logistic model.

    Attributes
    ----------
    mean, scale : ndarray, shape (F,)
        Feature standardisation.
    weights : ndarray, shape (1 + F + F (F + 1) / 2,)
        Coefficients of :func:`quadratic_terms`.
    feature_names : tuple of str
        The features it was trained on, in order (checked against the detector's).
    size_weights : ndarray, same shape as ``weights``
        Ridge coefficients of ``log(a_rim / a_fitted)``.
    size_sd : float
        Residual standard deviation of that regression (log units).
    centre_weights : ndarray, same shape as ``weights``
        Coefficients of the centre error's log variance (:func:`fit_log_variance`), after the shift.
    shift_weights : ndarray, same shape as ``weights``
        Ridge coefficients of the centre's shift along the image's sun direction, ``(c_rim - c_fitted) . s``,
        in units of the fitted semi-major axis.
    rim_scale : float
        Factor on both corrected semi-axes: the rim convention of the labels a model was adapted to,
        relative to that of its training frames (1 for a model trained on rendered frames).
    """

    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    feature_names: tuple
    size_weights: np.ndarray
    size_sd: float
    centre_weights: np.ndarray
    shift_weights: np.ndarray
    rim_scale: float = 1.0

    def __post_init__(self):
        f = len(self.feature_names)
        n = 1 + f + f * (f + 1) // 2
        if np.shape(self.mean) != (f,) or np.shape(self.scale) != (f,) or np.shape(self.weights) != (n,) \
                or any(np.shape(w) != (n,) for w in (self.size_weights, self.centre_weights, self.shift_weights)):
            raise ValueError(f"mean, scale, weights, size_weights, centre_weights, shift_weights: expected shapes "
                             f"({f},), ({f},), and ({n},) for the weights")
        for name in ("mean", "scale", "weights", "size_weights", "centre_weights", "shift_weights"):
            a = np.asarray(getattr(self, name))
            if a.dtype.kind not in "iuf" or not np.all(np.isfinite(a)):  # NaN weights score every rim NaN
                raise ValueError(f"{name}: expected finite numbers, got dtype {a.dtype}"
                                 + (" with NaN or inf" if a.dtype.kind in "iuf" else ""))
        if not np.all(np.asarray(self.scale) > 0):
            raise ValueError("scale: expected positive feature scales")
        if not (np.isfinite(self.size_sd) and self.size_sd >= 0):
            raise ValueError(f"size_sd: expected a non-negative number, got {self.size_sd!r}")
        if not (np.isfinite(self.rim_scale) and self.rim_scale > 0):
            raise ValueError(f"rim_scale: expected a number > 0, got {self.rim_scale!r}")

    def _design(self, features: np.ndarray) -> np.ndarray:
        x = np.asarray(features, dtype=float).reshape(-1, len(self.feature_names))
        return quadratic_terms((x - self.mean) / self.scale)

    def logit(self, features: np.ndarray) -> np.ndarray:
        """Log-odds of a crater for each row of ``features`` (N, F)."""
        return self._design(features) @ self.weights

    def probability(self, features: np.ndarray) -> np.ndarray:
        """Crater probability of each row of ``features`` (N, F)."""
        return _sigmoid(self.logit(features))

    def log_size_correction(self, features: np.ndarray) -> np.ndarray:
        """Predicted ``log(a_rim / a_fitted)`` per candidate: how far the rim crest lies beyond the
        fitted shading edge (degraded rims are rounded, their crest well outside the steepest wall)."""
        return self._design(features) @ self.size_weights

    def sun_shift(self, features: np.ndarray) -> np.ndarray:
        """Predicted shift of each rim's centre along the image's sun direction, in units of its fitted
        semi-major axis (positive towards the Sun)."""
        return self._design(features) @ self.shift_weights

    def centre_variance(self, features: np.ndarray) -> np.ndarray:
        """Predicted variance (px^2) of each centre coordinate's error, learned from rendered frames:
        the rim's departure from the shading model (rounded, overprinted rims), which the fit's own
        covariance does not see."""
        return _variance(self._design(features) @ self.centre_weights)

    def predict(self, features: np.ndarray) -> "Predictions":
        """Every output above for the rows of ``features`` (N, F), from one design matrix: the detector asks all
        four of each candidate, and the design (``1 + F + F (F + 1) / 2`` terms a row) costs more than the four
        products with it."""
        X = self._design(features)
        return Predictions(_sigmoid(X @ self.weights), X @ self.size_weights, X @ self.shift_weights,
                           _variance(X @ self.centre_weights))


class Predictions(NamedTuple):
    """The outputs of :meth:`Verifier.predict`, each (N,): as :meth:`Verifier.probability`,
    :meth:`~Verifier.log_size_correction`, :meth:`~Verifier.sun_shift` and :meth:`~Verifier.centre_variance`."""

    probability: np.ndarray
    log_size_correction: np.ndarray
    sun_shift: np.ndarray
    centre_variance: np.ndarray


def quadratic_terms(z: np.ndarray) -> np.ndarray:
    """Design matrix [1, z_i, z_i z_j (i <= j)] of standardised features z (N, F)."""
    n, f = z.shape
    out = np.empty((n, 1 + f + f * (f + 1) // 2))
    out[:, 0] = 1.0
    out[:, 1:f + 1] = z
    # Row by row of the upper triangle, i.e. in np.triu_indices order, into place: no index arrays' copies.
    k = f + 1
    for i in range(f):
        np.multiply(z[:, i:i + 1], z[:, i:], out=out[:, k:k + f - i])
        k += f - i
    return out


def _sigmoid(t: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * np.clip(t, -50, 50)))


def _variance(log_variance: np.ndarray) -> np.ndarray:
    return np.exp(np.clip(log_variance, -20, 10))


def standardisation(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and (floored) standard deviation of each feature column."""
    x = np.asarray(features, dtype=float)
    return x.mean(axis=0), np.maximum(x.std(axis=0), 1e-6)


def fit_ridge(features, target, mean, scale, *, l2: float = 1.0, sample_weight=None) -> tuple[np.ndarray, float]:
    """Ridge regression of ``target`` (the size correction ``log(a_rim / a_fitted)``, the centre's shift
    along the sun) on the quadratic terms, each row weighted by ``sample_weight`` (default 1); coefficients and
    the weighted residual SD."""
    X = quadratic_terms((np.asarray(features, dtype=float) - mean) / scale)
    y = np.asarray(target, dtype=float).reshape(-1)
    if X.shape[0] != y.shape[0] or X.shape[0] < X.shape[1]:
        raise ValueError(f"target: expected one value per feature row and at least {X.shape[1]} rows, "
                         f"got {y.shape[0]}")
    s = _sample_weights(sample_weight, len(y))
    penalty = np.full(X.shape[1], float(l2))
    penalty[0] = 1e-6
    w = np.linalg.solve((X * s[:, None]).T @ X + np.diag(penalty), X.T @ (s * y))
    return w, float(np.sqrt(np.average((y - X @ w) ** 2, weights=s)))


def _sample_weights(sample_weight, n: int) -> np.ndarray:
    """``sample_weight`` as n positive row weights (all 1 when None), or a ValueError naming it."""
    if sample_weight is None:
        return np.ones(n)
    s = np.asarray(sample_weight, dtype=float).reshape(-1)
    if s.shape != (n,) or not np.all(np.isfinite(s) & (s > 0)):
        raise ValueError(f"sample_weight: expected {n} positive finite weights, one per feature row")
    return s


def fit_log_variance(features, sq_error, mean, scale, *, l2: float = 1.0, sample_weight=None) -> np.ndarray:
    """Ridge regression of the log variance of a 2-D error from its squared norms ``sq_error``.

    With ``d^2 / 2`` exponential of mean ``sigma^2`` (two Gaussian coordinates), ``E[log(d^2 / 2)]``
    is ``log sigma^2 - gamma`` (Euler's constant): the regression of ``log(d^2 / 2) + gamma`` is
    one of ``log sigma^2``.
    """
    target = np.log(np.maximum(np.asarray(sq_error, dtype=float) / 2, 1e-6)) + np.euler_gamma
    return fit_ridge(features, target, mean, scale, l2=l2, sample_weight=sample_weight)[0]


def fit_logistic(features, labels, mean, scale, *, l2: float = 1.0, iterations: int = 30,
                 sample_weight=None) -> np.ndarray:
    """Quadratic logistic regression by penalised Newton iterations [1]_; the weights.

    ``l2`` is the ridge penalty on all but the constant coefficient (in units of one sample's
    log-likelihood); ``sample_weight`` weighs each row's log-likelihood (default 1).
    """
    X = quadratic_terms((np.asarray(features, dtype=float) - mean) / scale)
    penalty = np.full(X.shape[1], float(l2))
    penalty[0] = 1e-6
    return _penalised_logistic(X, labels, penalty, l2, iterations, sample_weight)


def _penalised_logistic(X, labels, penalty, l2, iterations: int = 30, sample_weight=None) -> np.ndarray:
    """Weights of the logistic regression of ``labels`` on the design ``X``, ridge ``penalty`` per column."""
    y = np.asarray(labels, dtype=float).reshape(-1)
    if X.shape[0] != y.shape[0]:
        raise ValueError(f"labels: expected one label per feature row, got {y.shape[0]} for {X.shape[0]}")
    if not (np.any(y == 1) and np.any(y == 0)):
        raise ValueError("labels: expected both classes present")
    if not l2 > 0:
        raise ValueError(f"l2: expected a number > 0, got {l2!r}")
    s = _sample_weights(sample_weight, len(y))
    w = np.zeros(X.shape[1])
    for _ in range(iterations):
        p = _sigmoid(X @ w)
        g = X.T @ (s * (p - y)) + penalty * w
        H = (X * (s * np.maximum(p * (1 - p), 1e-9))[:, None]).T @ X + np.diag(penalty)
        step = np.linalg.solve(H, g)
        w -= step
        if np.max(np.abs(step)) < 1e-7:
            break
    return w


def recalibrated(model: Verifier, features, labels, *, l2: float = 10.0, rim_scale: float = 1.0) -> Verifier:
    """``model`` adapted to another kind of imagery from labelled candidates.

    Platt scaling [2]_ of the model's logit ``t`` with a linear correction in its standardised features
    ``z``: ``p' = sigmoid(c0 + c1 t + v . z)``, fitted by penalised Newton iterations (``l2`` on ``v``
    only, so that with few labels the model stays the old one rescaled). ``t`` is linear in the quadratic
    design's terms and ``z`` is its linear part, so the result is again a :class:`Verifier`: weights
    ``c1 w + (c0, v, 0, ...)``, with the size, shift and centre models kept and ``rim_scale`` multiplied in.

    Parameters
    ----------
    model : Verifier
    features : ndarray, shape (N, F)
        Candidates of the new imagery (``nav.detect.candidate_ellipses``).
    labels : ndarray, shape (N,)
        1 where a candidate is a labelled crater, else 0; both must occur.
    l2 : float
        Ridge penalty on ``v`` (units of one candidate's log-likelihood).
    rim_scale : float
        The labels' rim size relative to the model's corrected rims.

    Returns
    -------
    Verifier
    """
    x = np.asarray(features, dtype=float).reshape(-1, len(model.feature_names))
    f = x.shape[1]
    z = (x - model.mean) / model.scale
    X = np.column_stack([np.ones(len(x)), model.logit(x), z])
    penalty = np.full(X.shape[1], float(l2))
    penalty[:2] = 1e-6
    c = _penalised_logistic(X, labels, penalty, l2)
    weights = c[1] * np.asarray(model.weights, dtype=float)
    weights[0] += c[0]
    weights[1:1 + f] += c[2:]
    return Verifier(model.mean, model.scale, weights, model.feature_names, model.size_weights, model.size_sd,
                    model.centre_weights, model.shift_weights, model.rim_scale * float(rim_scale))


def save_verifier(path, model: Verifier) -> None:
    """Write the model as ``.npz`` atomically (:func:`craternav.nav.csvfile.atomic_file`)."""
    with atomic_file(path, "verifier model", "wb") as fh:
        np.savez(fh, mean=model.mean, scale=model.scale, weights=model.weights,
                 feature_names=np.array(model.feature_names), size_weights=model.size_weights,
                 size_sd=np.array(model.size_sd), centre_weights=model.centre_weights,
                 shift_weights=model.shift_weights, rim_scale=np.array(model.rim_scale))


def load_verifier(path=MODEL_PATH) -> Verifier:
    """Read a model written by :func:`save_verifier`.

    Raises
    ------
    ValueError
        The file is missing, unreadable or not a verifier model.
    """
    keys = "mean, scale, weights, feature_names, size_weights, size_sd, centre_weights, shift_weights[, rim_scale]"

    def build(z):
        # Optional: 1 where absent, as in the shipped model.
        rim_scale = float(z["rim_scale"]) if "rim_scale" in z.files else 1.0
        return Verifier(z["mean"], z["scale"], z["weights"], tuple(str(n) for n in z["feature_names"]),
                        z["size_weights"], float(z["size_sd"]), z["centre_weights"], z["shift_weights"], rim_scale)

    return _load_npz(path, f"a verifier model (.npz with {keys})", build)


def _load_npz(path, expected: str, build):
    """``build(z)`` of the ``.npz`` archive ``z`` at ``path``; any failure is a ValueError naming the file and
    ``expected``."""
    try:
        z = np.load(os.fspath(path), allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):  # a .npy holds one array, a model many
            raise ValueError("not an .npz archive but one array")
        with z:
            return build(z)
    # np.load raises EOFError on an empty file, BadZipFile on a damaged .npz and ValueError on any other file
    # (it will not unpickle); arrays of the wrong shapes raise TypeError or the model's ValueError.
    except (OSError, KeyError, EOFError, TypeError, ValueError, zipfile.BadZipFile) as exc:
        # np.load's own words for a file that is no .npz read as advice to unpickle it: say what it is not.
        why = "not an .npz archive" if isinstance(exc, ValueError) and "pickle" in str(exc) else str(exc)
        raise ValueError(f"{path}: expected {expected}: {why}") from None


@lru_cache(maxsize=1)
def default_verifier() -> Verifier:
    """The shipped model, ``nav/detect_verifier.npz`` (read once)."""
    return load_verifier(MODEL_PATH)


#: Principal components of the patch whose second-order terms (with the scalars') join the patch's first-order ones
#: in :func:`centre_design`, and the factor on those terms, which penalises each 1 / factor^2 times as much as a
#: first-order term (four-fold cross-validation by run on the 16 training runs: centre RMS 1.170 px with the
#: first-order terms alone, 1.127 px with these, 1.139 / 1.149 px with 20 / 50 components, 1.123-1.130 px with
#: factors of 0.03-1, 1.218 px without the patch's first-order terms).
CENTRE_COMPONENTS = 30
CENTRE_QUADRATIC_WEIGHT = 0.1


@dataclass(frozen=True, eq=False)
class CentreModel:
    """A ridge regression from a detection's centre inputs to the offset of its crater's centre.

    The inputs (``nav.centres.centre_inputs``) are the rim's image patch, sampled on a ``grid`` x ``grid`` lattice
    over ``reach`` of the rim in the rim's own frame with its first axis along the sun, and a few scalars; the
    output is the offset in that frame, in units of the frame's axes (:meth:`offsets`). The terms
    (:func:`centre_design`) are the patch's values, and the second-order terms of the patch's leading principal
    components and the scalars: the offset is not linear in the shading. The model is applied to rims of
    semi-major axis up to ``max_axis_px``: beyond the rims it was trained on, it would extrapolate.

    Attributes
    ----------
    weights : ndarray, shape (T, 2)
        Coefficients of :func:`centre_design`'s T terms.
    intercept : ndarray, shape (2,)
    scalar_mean, scalar_scale : ndarray, shape (S,)
        Standardisation of the scalar inputs.
    basis : ndarray, shape (grid * grid, K)
        The patch's principal axes, and ``basis_scale`` (K,) the standard deviations along them.
    basis_scale : ndarray, shape (K,)
    grid : int
    reach : float
    max_axis_px : float
    """

    weights: np.ndarray
    intercept: np.ndarray
    scalar_mean: np.ndarray
    scalar_scale: np.ndarray
    basis: np.ndarray
    basis_scale: np.ndarray
    grid: int
    reach: float
    max_axis_px: float

    def __post_init__(self):
        s, k = np.shape(self.scalar_mean), np.shape(self.basis_scale)
        terms = _centre_terms(self.grid * self.grid, k[0], s[0]) if len(s) == len(k) == 1 else -1
        if len(s) != 1 or np.shape(self.scalar_scale) != s or np.shape(self.intercept) != (2,) \
                or np.shape(self.basis) != (self.grid * self.grid, k[0]) or np.shape(self.weights) != (terms, 2):
            raise ValueError(f"weights, intercept, scalar_mean, scalar_scale, basis, basis_scale: expected shapes "
                             f"(grid^2 + (K + S)(K + S + 3) / 2, 2), (2,), (S,), (S,), (grid^2, K), (K,) with grid "
                             f"{self.grid}")
        if not (np.all(np.asarray(self.scalar_scale) > 0) and np.all(np.asarray(self.basis_scale) > 0)):
            raise ValueError("scalar_scale, basis_scale: expected positive scales")
        if not (self.reach > 0 and self.max_axis_px > 0):
            raise ValueError(f"reach, max_axis_px: expected numbers > 0, got {self.reach!r}, {self.max_axis_px!r}")

    def offsets(self, patches: np.ndarray, scalars: np.ndarray) -> np.ndarray:
        """Predicted ``(along, across)`` offsets (N, 2) of the craters' centres in each rim's frame."""
        X = centre_design(patches, scalars, self.scalar_mean, self.scalar_scale, self.basis, self.basis_scale)
        return np.einsum("nk,kj->nj", X, self.weights) + self.intercept


def centre_design(patches, scalars, scalar_mean, scalar_scale, basis, basis_scale) -> np.ndarray:
    """Design matrix of :class:`CentreModel`: each patch (N, g, g) scaled to unit norm (its g^2 values weigh
    together about as one term), then the second-order terms of its projections on the principal axes ``basis``
    over their ``basis_scale`` and of the standardised scalars (N, S), times :data:`CENTRE_QUADRATIC_WEIGHT`."""
    p = np.asarray(patches, dtype=float)
    size = int(np.prod(p.shape[1:]))
    p = p.reshape(len(p), size)
    # einsum rather than a BLAS product: the detector calls this between its rim fits' threads, and a threaded BLAS
    # leaves its own threads spinning against them (on 2 cores, 197 ms a frame against 152 ms).
    z = np.hstack([np.einsum("nk,kj->nj", p, basis) / basis_scale,
                   (np.asarray(scalars, dtype=float) - scalar_mean) / scalar_scale])
    return np.hstack([p / math.sqrt(size), CENTRE_QUADRATIC_WEIGHT * quadratic_terms(z)[:, 1:]])


def _centre_terms(cells: int, components: int, scalars: int) -> int:
    """The number of :func:`centre_design`'s terms: a patch's cells, and the second-order terms (without the
    constant) of its components and the scalars."""
    z = components + scalars
    return cells + z * (z + 3) // 2


def fit_centre_model(patches, scalars, targets, weights, *, reach: float, max_axis_px: float, l2: float = 1.0,
                     components: int = CENTRE_COMPONENTS) -> CentreModel:
    """Weighted ridge regression of the centre offsets ``targets`` (N, 2) on :func:`centre_design`, the
    intercept unpenalised; ``weights`` (N,) weigh the samples, and the basis is the patches' leading
    ``components`` principal axes."""
    patches = np.asarray(patches, dtype=float)
    flat = patches.reshape(len(patches), int(np.prod(patches.shape[1:])))
    y = np.asarray(targets, dtype=float).reshape(-1, 2)
    w = np.asarray(weights, dtype=float).reshape(-1)
    if not l2 > 0:
        raise ValueError(f"l2: expected a number > 0, got {l2!r}")
    if not (int(components) == components and 0 < components <= flat.shape[1]):
        raise ValueError(f"components: expected an integer from 1 to {flat.shape[1]}, got {components!r}")
    terms = _centre_terms(flat.shape[1], components, np.shape(scalars)[-1])
    if not (len(flat) == len(y) == len(w) > terms):
        raise ValueError(f"targets, weights: expected one per patch and more than {terms} patches (the model's "
                         f"terms), got {len(y)} and {len(w)} for {len(flat)}")
    _, sv, vt = np.linalg.svd(flat - flat.mean(axis=0), full_matrices=False)
    basis, basis_scale = vt[:components].T, np.maximum(sv[:components] / math.sqrt(len(flat)), 1e-9)
    mean, scale = standardisation(scalars)
    X = centre_design(patches, scalars, mean, scale, basis, basis_scale)
    w = w / w.mean()
    mx, my = w @ X / w.sum(), w @ y / w.sum()
    Xc = X - mx
    coef = np.linalg.solve(Xc.T @ (Xc * w[:, None]) + l2 * np.eye(X.shape[1]), Xc.T @ ((y - my) * w[:, None]))
    return CentreModel(coef, my - mx @ coef, mean, scale, basis, basis_scale, patches.shape[1], float(reach),
                       float(max_axis_px))


def save_centre_model(path, model: CentreModel) -> None:
    """Write the model as ``.npz`` atomically (:func:`craternav.nav.csvfile.atomic_file`)."""
    with atomic_file(path, "centre model", "wb") as fh:
        np.savez(fh, weights=model.weights, intercept=model.intercept, scalar_mean=model.scalar_mean,
                 scalar_scale=model.scalar_scale, basis=model.basis, basis_scale=model.basis_scale,
                 grid=np.array(model.grid), reach=np.array(model.reach), max_axis_px=np.array(model.max_axis_px))


def load_centre_model(path=CENTRE_MODEL_PATH) -> CentreModel:
    """Read a model written by :func:`save_centre_model`.

    Raises
    ------
    ValueError
        The file is missing, unreadable or not a centre model.
    """
    def build(z):
        return CentreModel(z["weights"], z["intercept"], z["scalar_mean"], z["scalar_scale"], z["basis"],
                           z["basis_scale"], int(z["grid"]), float(z["reach"]), float(z["max_axis_px"]))

    return _load_npz(path, "a centre model (.npz with weights, intercept, scalar_mean, scalar_scale, basis, "
                           "basis_scale, grid, reach, max_axis_px)", build)


@lru_cache(maxsize=1)
def default_centre_model() -> CentreModel:
    """The shipped model, ``nav/detect_centres.npz`` (read once)."""
    return load_centre_model(CENTRE_MODEL_PATH)
