"""Pose-graph optimisation (paper 3.1, PGO): per-window predictions -> one trajectory (gtsam).

Unknowns per frame: Q_f = R_f^T (world_to_object rotation) and t_f. With that choice a
world-frame relative prediction M = R_{w->f} = R_f R_w^T is exactly gtsam's between measurement
Q_w^{-1} Q_f = R_w R_f^T = M^T, so every pair (i, j) inside every window becomes one
BetweenFactorRot3 (all pairs, not only consecutive ones: R_{i->j} = R_{w->j} R_{w->i}^T).
The gtsam geodesic residual equals the paper's Frobenius residual to first order. Absolute
translations enter as priors with weight lambda_abs; a robust kernel (Cauchy by default) keeps
a few wrong windows from bending the trajectory, and windows that disagree with their
neighbours (voting) or keep large residuals are dropped before the final solve; the gauge is
fixed by R_0 = I.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import gtsam
import numpy as np

from tasks.tracking_types import PoseGraphResult, WindowPredictions


@dataclass(frozen=True)
class PoseGraphConfig:
    """rotation_sigma_deg: scale of the rotation residuals (per axis); with the robust kernel,
    residuals beyond robust_k sigmas lose influence, so a sigma below the typical prediction noise
    lets the mutually consistent edges outvote the noisy ones (on the synthetic test capture with
    2 deg noise, 0.5 deg gave lower errors than 1 or 2 deg); lambda_abs: weight of the translation
    priors against the rotation terms (radians), so sigma_t = sigma_r / sqrt(lambda_abs);
    robust: "cauchy" | "huber" | "none"; robust_k: kernel width in sigmas; outlier_threshold_deg:
    a window whose median residual exceeds it is reported as an outlier."""

    rotation_sigma_deg: float = 0.5
    lambda_abs: float = 3.0
    robust: str = "cauchy"
    robust_k: float = 2.0
    outlier_threshold_deg: float = 4.0
    max_iterations: int = 100

    def to_attrs(self) -> dict:
        return asdict(self)


def _geodesic_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Angle between rotations A, B [..., 3, 3] in degrees."""
    tr = np.einsum("...ji,...ji->...", A, B)
    return np.degrees(np.arccos(np.clip((tr - 1) / 2, -1, 1)))


def window_pairs(windows: WindowPredictions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All edges: (window index, frame i, frame j, R_{i->j} [E, 3, 3], weight [E]) for i < j in a window."""
    F = windows.window_size
    a, b = np.triu_indices(F, k=1)
    conf = windows.rotation_weights()
    rel = np.einsum("wkab,wkcb->wkac", windows.rotations[:, b], windows.rotations[:, a])  # R_{w->j} R_{w->i}^T
    W = windows.n_windows
    widx = np.repeat(np.arange(W), len(a))
    i = (windows.window_starts[:, None] + a[None]).reshape(-1)
    j = (windows.window_starts[:, None] + b[None]).reshape(-1)
    weight = np.sqrt(conf[:, a] * conf[:, b]).reshape(-1)
    return widx, i, j, rel.reshape(-1, 3, 3), weight


def naive_chain(windows: WindowPredictions) -> np.ndarray:
    """The baseline: R_f = R_{f-1->f} R_{f-1}, from the window that starts at f-1 (or the last window
    holding both); translations are the mean of the predictions. -> object_to_world [N, 4, 4]."""
    N, F = windows.n_frames, windows.window_size
    by_start = {int(w): k for k, w in enumerate(windows.window_starts)}
    R = np.tile(np.eye(3), (N, 1, 1))
    for f in range(1, N):
        k = by_start.get(f - 1)
        if k is not None:
            step = windows.rotations[k, 1]
        else:
            k = max(i for i, w in enumerate(windows.window_starts) if w <= f - 1 and w + F > f)
            off = f - int(windows.window_starts[k])
            step = windows.rotations[k, off] @ windows.rotations[k, off - 1].T
        R[f] = step @ R[f - 1]
    poses = np.tile(np.eye(4), (N, 1, 1))
    poses[:, :3, :3] = R
    poses[:, :3, 3] = mean_translations(windows)
    return poses


def translation_weight_totals(windows: WindowPredictions) -> np.ndarray:
    """[N] summed translation confidence per frame (0 = no usable translation prediction)."""
    F = windows.window_size
    frames = (windows.window_starts[:, None] + np.arange(F)[None]).reshape(-1)
    return np.bincount(frames, weights=windows.translation_weights().reshape(-1), minlength=windows.n_frames)


def mean_translations(windows: WindowPredictions) -> np.ndarray:
    """Confidence-weighted mean of every window's t_f: [N, 3]; frames without any usable
    prediction are interpolated from their neighbours (all zero if no frame has one)."""
    N, F = windows.n_frames, windows.window_size
    frames = (windows.window_starts[:, None] + np.arange(F)[None]).reshape(-1)
    w = windows.translation_weights().reshape(-1)
    sums = np.stack([np.bincount(frames, weights=windows.translations.reshape(-1, 3)[:, d] * w, minlength=N)
                     for d in range(3)], axis=1)
    total = translation_weight_totals(windows)
    known = total > 0
    mean = sums / np.maximum(total, 1e-12)[:, None]
    if known.any() and not known.all():
        for d in range(3):
            mean[~known, d] = np.interp(np.flatnonzero(~known), np.flatnonzero(known), mean[known, d])
    return mean


def consensus_initialisation(windows: WindowPredictions, use_window: np.ndarray | None = None) -> np.ndarray:
    """Robust initial R_f [N, 3, 3]: frame by frame, every (used) window that holds f and the
    previous frame proposes R_{w->f} R_{w->f-1}^T R_{f-1}; the proposal closest to all others (a
    discrete geodesic median, one vote per window) wins. Frames no used window links to their
    predecessor keep the previous rotation."""
    N, F = windows.n_frames, windows.window_size
    use = np.ones(windows.n_windows, bool) if use_window is None else use_window
    R = np.zeros((N, 3, 3))
    R[0] = np.eye(3)
    starts = windows.window_starts
    for f in range(1, N):
        proposals = [windows.rotations[k, f - int(starts[k])] @ windows.rotations[k, f - 1 - int(starts[k])].T
                     @ R[f - 1] for k in np.flatnonzero(use & (starts <= f - 1) & (starts + F > f))]
        if not proposals:
            R[f] = R[f - 1]
            continue
        P = np.stack(proposals)
        cost = _geodesic_deg(P[:, None], P[None, :]).sum(axis=1)
        R[f] = P[int(np.argmin(cost))]
    return R


def _noise(dim: int, sigma: float, config: PoseGraphConfig) -> gtsam.noiseModel.Base:
    base = gtsam.noiseModel.Isotropic.Sigma(dim, sigma)
    if config.robust == "none":
        return base
    if config.robust == "cauchy":
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(config.robust_k)
    elif config.robust == "huber":
        kernel = gtsam.noiseModel.mEstimator.Huber.Create(config.robust_k)
    else:
        raise ValueError(f"unknown robust kernel {config.robust!r}: use cauchy, huber or none")
    return gtsam.noiseModel.Robust.Create(kernel, base)


def vote_outlier_windows(windows: WindowPredictions, threshold_deg: float,
                         min_support: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Local outlier test before any solve: several windows predict the same frame pair (i, j);
    an edge's disagreement is its distance to the closest other window's prediction of that pair
    (a correct edge has a correct partner unless every other window is wrong). A window is an
    outlier when fewer than ``min_support`` of its comparable edges have a partner within
    ``threshold_deg`` (a wrong window has none; a correct one among wrong neighbours keeps some).
    Returns (share of supported edges [W], outlier [W] bool)."""
    widx, ei, ej, rel, _ = window_pairs(windows)
    N = windows.n_frames
    pair = ei * N + ej
    order = np.argsort(pair, kind="stable")
    disagreement = np.full(len(pair), np.nan)
    bounds = np.flatnonzero(np.diff(pair[order])) + 1
    for group in np.split(order, bounds):
        if len(group) < 2:
            continue
        d = _geodesic_deg(rel[group][:, None], rel[group][None, :])
        np.fill_diagonal(d, np.inf)
        disagreement[group] = d.min(axis=1)
    per = disagreement.reshape(windows.n_windows, -1)
    comparable = np.isfinite(per).sum(axis=1)
    supported = (per <= threshold_deg).sum(axis=1)  # NaN compares False
    share = np.where(comparable > 0, supported / np.maximum(comparable, 1), 1.0)
    return share, share < min_support


def connected_components(windows: WindowPredictions, use_window: np.ndarray) -> np.ndarray:
    """[N] component label per frame (frames linked through overlapping used windows share one;
    -1 = in no used window). Labels are the first frame of each component."""
    N, F = windows.n_frames, windows.window_size
    parent = np.arange(N)

    def root(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    covered = np.zeros(N, bool)
    for w in windows.window_starts[use_window]:
        covered[w:w + F] = True
        for g in range(w + 1, w + F):
            a, b = root(g), root(int(w))
            parent[max(a, b)] = min(a, b)
    return np.array([root(f) if covered[f] else -1 for f in range(N)])


def main_component(labels: np.ndarray) -> np.ndarray:
    """[N] bool: frames of the largest component."""
    valid = labels >= 0
    if not valid.any():
        return np.zeros(len(labels), bool)
    return labels == np.bincount(labels[valid]).argmax()


def _solve(windows: WindowPredictions, config: PoseGraphConfig, use_window: np.ndarray, labels: np.ndarray,
           R_init: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float, int]:
    """One LM solve on the edges of ``use_window`` [W]; ``labels`` [N] from connected_components.
    The first frame of every component is held at its initial value (the gauge; components have
    no edge between them). Frames in no used window keep R_init. Returns R [N, 3, 3], t [N, 3],
    initial/final error, iterations."""
    frames = labels >= 0
    N = windows.n_frames
    X = gtsam.symbol_shorthand.X  # rotation Q_f = R_f^T
    T = gtsam.symbol_shorthand.T  # translation t_f
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    sigma_r = np.radians(config.rotation_sigma_deg)
    widx, ei, ej, rel, weight = window_pairs(windows)
    models: dict[float, gtsam.noiseModel.Base] = {}
    for k, i, j, M, wgt in zip(widx, ei, ej, rel, weight):
        if wgt <= 0 or not use_window[k] or not (frames[i] and frames[j]):
            continue
        key = round(float(wgt), 6)
        if key not in models:
            models[key] = _noise(3, sigma_r / np.sqrt(key), config)
        graph.add(gtsam.BetweenFactorRot3(X(int(i)), X(int(j)), gtsam.Rot3(M.T), models[key]))
    for gauge in np.unique(labels[frames]):
        graph.add(gtsam.PriorFactorRot3(X(int(gauge)), gtsam.Rot3(R_init[gauge].T),
                                        gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    sigma_t = sigma_r / np.sqrt(config.lambda_abs)
    t_conf = windows.translation_weights()
    for k, w in enumerate(windows.window_starts):
        for o in range(windows.window_size):
            if t_conf[k, o] > 0:
                graph.add(gtsam.PriorFactorPoint3(T(int(w) + o), windows.translations[k, o],
                                                  _noise(3, sigma_t / np.sqrt(t_conf[k, o]), config)))
    t0 = mean_translations(windows)
    for f in np.flatnonzero(translation_weight_totals(windows) <= 0):  # keep the system well-posed
        graph.add(gtsam.PriorFactorPoint3(T(int(f)), t0[f], gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
    for f in range(N):
        if frames[f]:
            values.insert(X(f), gtsam.Rot3(R_init[f].T))
        values.insert(T(f), t0[f])
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.max_iterations)
    params.setRelativeErrorTol(1e-7)
    optimiser = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    initial_error = float(graph.error(values))
    result = optimiser.optimize()
    R = R_init.copy()
    for f in np.flatnonzero(frames):
        R[f] = result.atRot3(X(int(f))).matrix().T
    t = np.stack([result.atPoint3(T(f)) for f in range(N)])
    return R, t, initial_error, float(graph.error(result)), int(optimiser.iterations())


def optimise_pose_graph(windows: WindowPredictions, config: PoseGraphConfig = PoseGraphConfig(),
                        initial_rotations: np.ndarray | None = None) -> PoseGraphResult:
    """Levenberg-Marquardt over R_f, t_f; returns object_to_world [N, 4, 4] and per-window residuals.

    Windows that disagree with their neighbours on shared frame pairs are set aside first
    (vote_outlier_windows: a local test, immune to a bad initialisation). Pass 1 solves with the
    rest under the robust kernel from a consensus initialisation; windows whose median residual then
    exceeds the outlier threshold are dropped too and pass 2 re-solves without them (a robust kernel
    down-weights outliers, dropping them removes their pull entirely). Frames that no inlier window
    links to the rest (e.g. frame 0 when the only window holding it is an outlier) cannot be
    placed: they take the rotation of the nearest linked frame. Runs of frames linked to each
    other but not to the largest run (a gap of consecutive wrong windows) are solved on their own
    and joined by the initialisation (rotation held over the gap). Both kinds are reported in
    ``unsupported``. Finally R_0 = I is restored (the canonical gauge) by a constant right factor.
    """
    started = time.perf_counter()
    N, W = windows.n_frames, windows.n_windows
    _, voted_out = vote_outlier_windows(windows, config.outlier_threshold_deg)
    use = ~voted_out if (~voted_out).any() else np.ones(W, bool)
    R0 = consensus_initialisation(windows, use) if initial_rotations is None else initial_rotations
    R, t, initial_error, _, it1 = _solve(windows, config, use, connected_components(windows, use), R0)
    med, _ = _window_residuals(windows, R)
    inlier = use & (med <= config.outlier_threshold_deg)
    if not inlier.any():
        inlier = use
    labels = connected_components(windows, inlier)
    R, t, _, final_error, it2 = _solve(windows, config, inlier, labels, R)
    linked = np.flatnonzero(labels >= 0)
    for f in np.flatnonzero(labels < 0):
        R[f] = R[linked[np.argmin(np.abs(linked - f))]]
    supported = main_component(labels)
    R = R @ R[0].T  # canonical orientation = first frame
    poses = np.tile(np.eye(4), (N, 1, 1))
    poses[:, :3, :3] = R
    poses[:, :3, 3] = t
    med, mx = _window_residuals(windows, R)
    return PoseGraphResult(poses, med, mx, ~inlier, initial_error, final_error, it1 + it2,
                           time.perf_counter() - started, ~supported)


def _window_residuals(windows: WindowPredictions, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median and max [W] angle between each window's predicted R_{i->j} and R_j R_i^T."""
    widx, ei, ej, rel, _ = window_pairs(windows)
    residual = _geodesic_deg(rel, np.einsum("eab,ecb->eac", R[ej], R[ei]))
    W = windows.n_windows
    per = residual.reshape(W, -1)  # edges are grouped by window, the same count per window
    return np.median(per, axis=1), np.max(per, axis=1)
