"""Sub-frame clock offset between unsynchronised cameras.

Camera ``c``'s frame ``k`` shows the scene at ``t0_c + k / fps_c`` in the reference clock (docs/design.md).
The offset estimated here is ``t0_c - t0_ref`` in seconds: to pair camera ``c`` with the reference at
reference time ``t``, sample camera ``c`` at its own clock time ``t - offset``.

Three methods, all working on the continuous (Fourier-upsampled) filtered tracks of ``kinesync.filtering``:

``peak``
    The classic method: the time of the highest point (smallest ``v_px``) of one marker in each view;
    ``offset = t_peak_ref - t_peak_cam``. Faithful to the original, so it is wrong when the views do not see
    the same maximum or when the motion is periodic (several similar maxima); both are reported as warnings.
``xcorr``
    Normalised cross-correlation of the vertical image coordinates, pooled over the markers both cameras see.
    Each marker's straight-line trend (perspective drift while crossing the view) is removed first. The
    coarse search uses the biased estimate (sum over the overlap / reference length) so that short overlaps
    cannot win by chance; the refinement de-means and normalises each marker over the overlap at each lag
    and interpolates the maximum by a parabola.
``geometric`` (default)
    Minimises the DLT reconstruction residual: at every reference frame time the markers are triangulated
    from the reference and the lagged camera and reprojected; the cost is the mean over (frame, marker)
    pairs of the squared RMS reprojection error, capped (``cap_px``, raised to 5x the data's median pair
    residual when that is larger) so that a few bad pairs (mislabels, occlusions) cannot drive it. The
    reprojection residual is used rather than the symmetric epipolar distance because it is in the units of
    the reconstruction residual reported later and extends unchanged to more cameras; for two cameras both
    are first-order equivalent (Sampson). It needs no assumption that the views see the same extremum.
    Coarse grid (half a frame) over ``+-search_s`` (default: every offset at which the records overlap), a
    fine grid (1/40 frame) around the best, then bounded Brent on the continuously sampled cost; the
    refinement keeps one set of (frame, marker) pairs (those valid at every lag of the fine window), so that
    pairs entering at the track ends cannot make it jump.
    With two cameras only motion across the epipolar lines informs the offset: walking along X is nearly
    along them, so cameras at different heights sync better.

Each non-reference camera is synchronised pairwise against the reference, at its own frame rate. Samples
inside or within ``edge_trim_frames`` of a gap-filled stretch (``filled``) are not used (``use_filled``).
With three or more cameras (``all_pairs``, geometric without drift) every other pair of cameras is
synchronised as well, and the offsets are the weighted least-squares solution of all the pairwise offsets
(:func:`network_offsets`): a camera whose pair with the reference is weak (a poor calibration, little
motion across their epipolar lines, a short common view) then leans on the pairs that see it better.

Clock drift (``drift=True``): camera ``c``'s frame ``k`` shows the scene at ``t0_c + k (1 + drift_c) /
fps_c`` (a camera whose clock runs fast or slow, or a 29.97 fps camera declared 30). After the offset search
``(t0_c, drift_c)`` are refined jointly on the same geometric cost; ``SyncResult.drift`` holds the rates
(0.0 when not estimated) and :func:`kinesync.reconstruct.reconstruct_trial` samples camera ``c`` at its
clock time ``(t - t0_c) / (1 + drift_c)``. A 1.6 s trial pins a drift only to ~1e-3 (gait) or ~3e-3 (rod):
it matters for long trials or large rate errors, not for the 100 ppm of a normal camera clock.
Label swaps (``swap_pairs``, e.g. the two ends of a rod that an image rule may label mirrored in some views)
and permutations (``label_groups``, e.g. the three foot markers, whose image-geometry labels a view from
the front can permute) are tried for every non-reference camera; the assignment with the lowest
reconstruction residual is kept. With ``swap_pairs`` only (a rod) the swap is decided per sample
(``swap_per_sample``): the ends carry no identity, and a labeller that loses them where they merge in a view
along the rod may exchange them for the rest of the trial.

Uncertainty (1 sigma, s). ``geometric``: the larger of the Gauss-Newton value from the curvature of the
cost and the residual variance, ``var = J0 / (N_eff c2)`` with ``N_eff = N * 2 cutoff_hz / fps_ref`` (a track
low-passed at ``cutoff_hz`` holds ``2 cutoff_hz`` independent samples per second), and a moving-block
bootstrap over reference frames. On the synthetic tests the error SD equals this sigma within about 10 %, so
``|error| <= 3 sigma`` is the coverage rule. ``xcorr``: block bootstrap (noise only). ``peak``: noise-only
propagation ``sigma_t = sigma_v' / |v''|`` at each peak. Neither of the last two sees the view-dependent bias
of comparing vertical image coordinates of different views, which is usually larger.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from scipy.optimize import minimize_scalar

from kinesync.dlt import project, triangulate, undistort_pixels
from kinesync.errors import SyncError
from kinesync.filtering import sample_tracks

__all__ = ["METHODS", "NetworkSolution", "SyncResult", "estimate_offsets", "network_offsets"]

METHODS = ("geometric", "xcorr", "peak")

_COARSE_STEP_FRAMES = 0.5  # coarse grid step, in frames of the faster camera
_FINE_HALF_WIDTH = 20  # fine grid: 2 * 20 + 1 points over +- one coarse step
_MIN_PAIRS = 20  # fewest (frame, marker) pairs a lag needs to be considered
_REF_PER_FRAME = 1  # reference sample times per reference frame interval
_MAX_RECENTRE = 8  # fine-window moves allowed when the fine optimum sits on the window's edge
_MIN_REPLICATES = 10  # fewer usable bootstrap replicates give no bootstrap sigma (NaN)
# A pair of non-reference cameras whose offset disagrees with the reference pairs by more than this many
# frames (and 5 sigma) is broken (a wrong minimum or label assignment), not noisy: it is left out of the
# network. Sub-frame errors of good pairs on simulated and recorded studies stay below 0.04 frame.
_NETWORK_GROSS_FRAMES = 0.1


@dataclass
class SyncResult:
    """Clock offsets of the non-reference cameras.

    Attributes
    ----------
    reference : str
        Reference camera (offset 0 by definition; not listed in the dictionaries below).
    method : str
        Method actually used (``"geometric"`` when ``peak`` fell back, see ``details[cam]["fallbacks"]``).
    offsets_s : dict[str, float]
        Camera -> ``t0_cam - t0_ref`` in seconds.
    offsets_frames : dict[str, float]
        The same offsets in frames **of that camera** (``offsets_s[cam] * fps[cam]``).
    uncertainty_s : dict[str, float]
        Camera -> 1-sigma uncertainty of the offset in seconds.
    swapped : dict[str, list[tuple[str, str]]]
        Camera -> label exchanges found in that camera (relative to the reference), from ``swap_pairs`` and
        ``label_groups``, to be applied one after another (:func:`kinesync.reconstruct.apply_swaps`).
    drift : dict[str, float]
        Camera -> clock-rate difference ``drift_c`` (dimensionless; 0.0 when not estimated): camera ``c``'s
        frame ``k`` shows the scene at ``t0_c + k (1 + drift_c) / fps_c`` in the reference clock, so the
        camera's clock time of reference time ``t`` is ``(t - t0_c) / (1 + drift_c)``.
    details : dict
        Camera -> diagnostics: ``method``, ``residual_px`` (robust RMS reprojection residual at the
        optimum, px; per-pair values capped at ``cap_px``), ``n_pairs``, ``overlap_s``, ``curve`` (grid
        step, contrast = median/best cost, runner-up minimum and its cost ratio), ``swap_residual_px``
        (best coarse-grid residual per label assignment, ``"identity"`` or e.g. ``"A<->B"``),
        ``uncertainty_method`` and the sigma components, ``fallbacks`` and ``warnings`` (lists of str;
        every warning is also issued with :func:`warnings.warn`).
    source : str
        Name of the trial, for messages.
    network : dict
        With ``all_pairs`` and three or more cameras: ``pairs`` (every pair's ``cameras``, ``offset_s`` of
        the second against the first, ``sigma_s``, ``residual_s`` against the solution and whether it was
        ``used``, and its own ``warnings``, which are not issued), ``birge_ratio`` (sqrt of the weighted
        chi-square per degree of freedom), ``sigma_s`` (the least-squares sigma of each offset, which takes
        the pairs as independent; ``uncertainty_s`` keeps the reference pair's, see ``all_pairs``) and
        ``reference_pairs_offsets_s`` (each camera's offset from its pair with the reference alone); ``{}``
        otherwise.
    """

    reference: str
    method: str
    offsets_s: dict[str, float]
    offsets_frames: dict[str, float]
    uncertainty_s: dict[str, float]
    swapped: dict[str, list[tuple[str, str]]]
    details: dict = field(default_factory=dict)
    source: str = "<trial>"
    drift: dict[str, float] = field(default_factory=dict)
    network: dict = field(default_factory=dict)

    def drift_of(self, camera: str) -> float:
        """``drift[camera]``, 0.0 for the reference or a camera whose drift was not estimated."""
        return float(self.drift.get(camera, 0.0))

    def to_dict(self) -> dict:
        """JSON-ready copy: plain Python floats/ints/str/lists, keys sorted recursively."""
        return _plain(
            {
                "reference": self.reference,
                "method": self.method,
                "source": self.source,
                "offsets_s": self.offsets_s,
                "offsets_frames": self.offsets_frames,
                "uncertainty_s": self.uncertainty_s,
                "drift": {cam: self.drift_of(cam) for cam in self.offsets_s},
                "swapped": {cam: [list(p) for p in pairs] for cam, pairs in self.swapped.items()},
                "details": self.details,
                "network": self.network,
            }
        )


def _plain(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _plain(obj[k]) for k in sorted(obj, key=str)}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    return obj


# ----------------------------------------------------------------------------------------------------------
# public entry point


def estimate_offsets(
    filtered: Mapping[str, pd.DataFrame],
    calibrations: Mapping[str, Any] | None,
    /,
    *,
    reference: str,
    fps: Mapping[str, float],
    markers: Sequence[str],
    method: str = "geometric",
    search_s: float | None = None,
    swap_pairs: Sequence[tuple[str, str]] = (),
    label_groups: Sequence[Sequence[str]] = (),
    min_overlap_s: float = 0.5,
    peak_marker: str | None = None,
    min_vertical_range_px: float = 2.0,
    cap_px: float = 5.0,
    cutoff_hz: float = 6.0,
    block_s: float = 0.25,
    edge_trim_frames: float = 2.0,
    n_bootstrap: int = 200,
    seed: int = 0,
    use_filled: bool = False,
    drift: bool = False,
    max_drift: float = 0.01,
    swap_per_sample: bool = True,
    all_pairs: bool = True,
    source: str = "<trial>",
) -> SyncResult:
    """Estimate the clock offset ``t0_cam - t0_ref`` of every camera against the reference.

    Parameters
    ----------
    filtered : dict[str, DataFrame]
        Camera -> filtered table (``kinesync.filtering.filter_tracks``: ``time_s`` in the camera's clock,
        ``marker``, ``u_px``, ``v_px``, ``segment``; upsampled).
    calibrations : dict[str, ndarray (11,) or CalibrationResult] or None
        Camera -> DLT coefficients L1..L11 (mm -> px), or a :class:`kinesync.dlt.CalibrationResult` whose
        lens ``distortion`` is then removed from that camera's tracks first. Needed for ``geometric``, for
        the ``peak`` fallback and to decide label swaps; may be None for ``peak``/``xcorr`` without
        ``swap_pairs``.
    reference : str
        Reference camera (``t0 = 0``).
    fps : dict[str, float]
        Camera -> frame rate in Hz.
    markers : sequence of str
        Markers to use (in study order). Markers missing from a camera are dropped with a warning.
    method : {"geometric", "xcorr", "peak"}
        Estimation method (module docstring).
    search_s : float, optional
        Offsets searched in ``[-search_s, +search_s]`` seconds. None (default): every offset at which a
        camera's record overlaps the reference's by ``min_overlap_s`` (cameras started by hand can be
        seconds apart; the coarse search costs ~0.01 s per extra second on a 2.7 s gait trial).
    swap_pairs : sequence of (str, str)
        Label pairs that may be swapped in a non-reference camera (e.g. ``[("A", "B")]`` for a rod).
    label_groups : sequence of sequences of str
        Groups of labels whose every permutation is tried in a non-reference camera (e.g.
        ``[("ankle", "heel", "toe")]``: a labeller that orders the foot markers by their image geometry can
        permute them in a view from the front or behind). The result's ``swapped`` holds the exchanges, in
        the order they are applied.
    min_overlap_s : float
        Least time (s, reference clock) in which both cameras must see at least one common marker for a
        lag to be considered.
    peak_marker : str, optional
        Marker for ``peak``; default: the one with the largest vertical range in the reference.
    min_vertical_range_px : float
        ``peak`` needs at least this vertical range (px) of its marker in every camera; otherwise it falls
        back to ``geometric`` (recorded in ``details`` and warned).
    cap_px : float
        Per-pair residual cap (px) of the robust geometric cost; raised to 5x the smallest median pair
        residual over the search when the data's residuals are larger (reported in ``details``).
    cutoff_hz : float
        Low-pass cut-off (Hz) the tracks were filtered with; sets the effective number of independent samples
        (``2 cutoff_hz`` per second) in the uncertainty.
    block_s : float
        Block length (s) of the moving-block bootstrap.
    edge_trim_frames : float
        Samples closer than this many reference frames to either end of a track segment are not used (the
        filter does not reduce the noise of the end samples).
    n_bootstrap : int
        Bootstrap replicates; below 10 there is no bootstrap sigma (``geometric`` then keeps the
        Gauss-Newton one, ``xcorr`` has none: NaN).
    seed : int
        Seed of the bootstrap's random generator (results are deterministic).
    use_filled : bool
        Also use samples that lean on gap-filled (PCHIP, ``filled``) frames. Off by default: filled gaps are
        invented motion, and next to a gap where two blobs merged the centroids are pulled: on a rendered
        3-camera walk whose outer view merges heel and ankle for a few frames the offset was 0.089 frame
        off with them and 0.011 without them and the ``edge_trim_frames`` next to them (other scenes: a
        similar or slightly larger scatter, from the fewer samples).
    drift : bool
        Also estimate each camera's clock-rate difference ``drift_c`` (``SyncResult.drift``): after the
        offset search, ``(offset, drift)`` are refined jointly on the geometric cost (grid over
        ``+-max_drift`` and +- one coarse step, then a finer grid fitted by a 2D quadratic; uncertainty
        from its 2x2 Gauss-Newton curvature). Needs ``method="geometric"``. Off: every drift is 0.0 (the
        accepted behaviour).
    max_drift : float
        Largest ``|drift_c|`` searched (dimensionless; 0.01 = 1 %, e.g. 29.97 vs 30 fps is 0.001).
    swap_per_sample : bool
        ``geometric`` with ``swap_pairs`` and no ``label_groups`` (a rod): every sample takes the swap that
        fits it best, so that a camera whose labeller exchanged the ends somewhere in the trial (where they
        merged, in a view along the rod) still gives the offset; ``swapped`` is then the swap of most
        samples at the optimum, and ``details[cam]["samples_per_assignment"]`` counts them (the
        reconstruction relabels the others frame by frame,
        :func:`kinesync.reconstruct.resolve_label_groups` with ``interchangeable``). Measured on a rendered
        5-camera rod trial whose third camera saw the lateral rod end-on (ends merged for 8 frames, swapped
        before): that camera's offset 28.95 frames off with one swap for the trial, 0.00x with this.
        False: one swap per camera for the whole trial.
    all_pairs : bool
        With three or more cameras and ``geometric`` without ``drift``: also synchronise every pair of
        non-reference cameras (the same estimate, with the first of the two as the pair's reference) and
        take each camera's offset from all the pairs by weighted least squares (:func:`network_offsets`;
        ``SyncResult.network``). The pairs with the reference stay the anchors: a pair of other cameras that
        disagrees with them by more than 0.1 frame and 5 sigma is left out (warned); the label exchanges
        (``swapped``), ``details`` and ``uncertainty_s`` are those found against the reference. Measured
        with the workflow's tracks and calibrations from clicks: on 6 simulated studies (3-6 cameras,
        320x240 and 640x480, model and recorded walks; 30 gait and rod trials) offset RMS error 0.0076 ->
        0.0063 frame, mean 3D error (gait RMSE, rod separation) 0.272 -> 0.259 mm against 0.255 mm with the
        true offsets (the 6-camera walks 0.657/0.724 -> 0.546/0.590 mm); in the benchmark (section 4b: 3, 4
        and 6 cameras, 15 trials, refined calibrations) 0.0053 -> 0.0046 frame and 0.232 -> 0.231 mm (true
        offsets 0.221), one trial up by 0.015 mm. The offsets gain more than the 3D error, which the
        calibrations dominate. Costs (C - 1)(C - 2) / 2 more pair estimates for C cameras.
    source : str
        Trial name used in messages.

    Returns
    -------
    SyncResult

    Raises
    ------
    SyncError
        Unknown method or camera, no common marker, too little overlap at every lag, a ``peak_marker``
        not seen by a camera, or missing calibrations.

    Warns
    -----
    UserWarning
        The ``peak`` -> ``geometric`` fallback, dropped markers, an ambiguous or flat cost curve, a
        residual far above the tracking noise, periodic maxima or an out-of-range ``peak`` offset (each
        also listed in ``details[cam]["warnings"]``).
    """
    if method not in METHODS:
        raise SyncError(f"{source}: unknown sync method {method!r}; choose one of {', '.join(METHODS)}")
    if reference not in filtered:
        raise SyncError(f"{source}: reference camera {reference!r} has no filtered tracks")
    cameras = [c for c in filtered if c != reference]
    if not cameras:
        raise SyncError(f"{source}: need at least two cameras to synchronise, got only {reference!r}")
    for cam in [reference, *cameras]:
        if cam not in fps or not fps[cam] > 0:
            raise SyncError(f"{source}: no valid frame rate for camera {cam!r}")
    if search_s is not None and not search_s > 0:
        raise SyncError(
            f"{source}: search_s must be positive (or None: every overlapping offset), got {search_s}"
        )
    if drift and method != "geometric":
        raise SyncError(f"{source}: drift estimation needs method='geometric', got {method!r}")
    if drift and not 0 < max_drift < 0.5:
        raise SyncError(f"{source}: max_drift must be in (0, 0.5), got {max_drift}")
    pair_inputs = (filtered, calibrations)
    pair_kw = {
        "fps": fps,
        "markers": markers,
        "method": "geometric",
        "search_s": search_s,
        "swap_pairs": swap_pairs,
        "label_groups": label_groups,
        "min_overlap_s": min_overlap_s,
        "cap_px": cap_px,
        "cutoff_hz": cutoff_hz,
        "block_s": block_s,
        "edge_trim_frames": edge_trim_frames,
        "n_bootstrap": n_bootstrap,
        "seed": seed,
        "use_filled": use_filled,
        "swap_per_sample": swap_per_sample,
        "all_pairs": False,
    }
    filtered, calibrations = _undistorted(filtered, calibrations)
    if not use_filled:
        filtered = {
            c: _flag_filled(df, float(edge_trim_frames) / float(fps[c])) if c in fps else df
            for c, df in filtered.items()
        }
    needs_calib = method == "geometric" or bool(swap_pairs) or bool(label_groups)
    if needs_calib:
        _check_calibrations(calibrations, [reference, *cameras], source)

    if search_s is None:
        search_s = _overlap_range_s(filtered, reference, cameras, float(min_overlap_s), float(fps[reference]))
    ctx = _Context(
        reference=reference,
        fps_ref=float(fps[reference]),
        search_s=float(search_s),
        min_overlap_s=float(min_overlap_s),
        cap_px=float(cap_px),
        block_s=float(block_s),
        cutoff_hz=float(cutoff_hz),
        edge_trim_s=float(edge_trim_frames) / float(fps[reference]),
        n_bootstrap=int(n_bootstrap),
        seed=int(seed),
        source=source,
    )
    ref_df = filtered[reference]
    ref_markers = set(ref_df["marker"].unique()) if len(ref_df) else set()

    used_method = method
    fallback_note: str | None = None
    if method == "peak":
        try:
            chosen = _choose_peak_marker(filtered, [reference, *cameras], markers, peak_marker, source)
            _check_vertical_range(filtered, [reference, *cameras], chosen, min_vertical_range_px, source)
        except _NoVerticalMotion as exc:
            fallback_note = f"peak -> geometric: {exc}"
            warnings.warn(f"{source}: {fallback_note}", UserWarning, stacklevel=2)
            _check_calibrations(calibrations, [reference, *cameras], source)
            used_method = "geometric"
            chosen = None
    offsets_s: dict[str, float] = {}
    offsets_frames: dict[str, float] = {}
    uncertainty_s: dict[str, float] = {}
    swapped: dict[str, list[tuple[str, str]]] = {}
    details: dict[str, dict] = {}
    drifts: dict[str, float] = {}
    for cam in cameras:
        cam_df = filtered[cam]
        cam_markers = set(cam_df["marker"].unique()) if len(cam_df) else set()
        common = [m for m in markers if m in ref_markers and m in cam_markers]
        notes: list[str] = []
        dropped = [m for m in markers if m not in common]
        if dropped:
            notes.append(
                f"markers not seen by both {reference!r} and {cam!r}, not used: {', '.join(dropped)}"
            )
        if not common:
            raise SyncError(
                f"{source}: no marker is seen by both {reference!r} and {cam!r} "
                f"(requested: {', '.join(markers) or 'none'})"
            )
        have_calib = calibrations is not None and reference in calibrations and cam in calibrations
        pair = _Pair(ctx, ref_df, cam_df, cam, float(fps[cam]), common, calibrations if have_calib else None)
        assignments = _assignments(common, swap_pairs, label_groups)
        if used_method == "geometric":
            per_sample = swap_per_sample and not label_groups and len(assignments) > 1
            est = _estimate_geometric(pair, assignments, per_sample=per_sample)
            if drift:
                perm = (
                    np.stack([p for p, _ in assignments])
                    if per_sample
                    else next(p for p, used in assignments if used == est["swapped"])
                )
                est.update(_refine_drift(pair, perm, est, float(max_drift)))
        elif used_method == "xcorr":
            est = _estimate_xcorr(pair, assignments)
        else:
            est = _estimate_peak(pair, assignments, chosen, cutoff_hz)
        est["warnings"] = notes + est.get("warnings", [])
        est["fallbacks"] = [fallback_note] if fallback_note else []
        if fallback_note:
            est["warnings"].insert(0, fallback_note)
        for note in est["warnings"]:
            if note != fallback_note:
                warnings.warn(f"{source}: camera {cam!r}: {note}", UserWarning, stacklevel=2)
        offsets_s[cam] = float(est.pop("offset_s"))
        uncertainty_s[cam] = float(est.pop("sigma_s"))
        offsets_frames[cam] = offsets_s[cam] * float(fps[cam])
        drifts[cam] = float(est.pop("drift", 0.0))
        swapped[cam] = [tuple(p) for p in est.pop("swapped")]
        est["method"] = used_method
        details[cam] = est
    network: dict = {}
    if all_pairs and used_method == "geometric" and not drift and len(cameras) >= 2:
        network = _network_adjust(
            pair_inputs, pair_kw, reference, cameras, offsets_s, uncertainty_s, fps, source
        )
        for cam in cameras:
            offsets_frames[cam] = offsets_s[cam] * float(fps[cam])
    return SyncResult(
        reference=reference,
        method=used_method,
        offsets_s=offsets_s,
        offsets_frames=offsets_frames,
        uncertainty_s=uncertainty_s,
        swapped=swapped,
        details=details,
        source=source,
        drift=drifts,
        network=network,
    )


# ----------------------------------------------------------------------------------------------------------
# all pairs: the network adjustment


@dataclass
class NetworkSolution:
    """Offsets of every camera from pairwise offsets (:func:`network_offsets`).

    Attributes
    ----------
    offsets_s : dict[str, float]
        Camera -> ``t0_cam - t0_ref``, s (the reference is not listed).
    sigma_s : dict[str, float]
        Camera -> 1-sigma uncertainty, s: from the weighted normal equations, times ``birge_ratio`` when
        that is above 1.
    used : ndarray of bool, shape (K,)
        Which of the K pairs entered the solution.
    residual_s : ndarray, shape (K,)
        Each pair's offset minus the solution's difference of its two cameras, s.
    birge_ratio : float
        ``sqrt(chi2 / dof)`` of the used pairs (their residuals in units of their sigmas); 1.0 without
        degrees of freedom.
    """

    offsets_s: dict[str, float]
    sigma_s: dict[str, float]
    used: np.ndarray
    residual_s: np.ndarray
    birge_ratio: float


def network_offsets(
    pairs: Sequence[tuple[str, str, float, float]], /, *, reference: str, gross_s: float
) -> NetworkSolution:
    """Each camera's clock offset from the offsets of camera pairs, by weighted least squares.

    The unknowns are ``o_c = t0_c - t0_ref``; a pair ``(i, j)`` measures ``o_j - o_i`` with its sigma,
    and the solution minimises the sum of the squared misfits over sigma squared (the reference's offset is
    0). Pairs with the reference are the anchors and are always used; a pair of two other cameras is left
    out when it disagrees with what their reference pairs give by more than ``max(gross_s, 5 sigma)``
    (sigma of the difference), i.e. when it is broken rather than noisy.

    Parameters
    ----------
    pairs : sequence of (first, second, offset_s, sigma_s)
        ``offset_s`` = ``t0_second - t0_first`` (s) with its 1-sigma uncertainty (s). Every camera needs a
        pair with the reference, whose sigma must be finite and positive; other pairs with a sigma that is
        not are left out.
    reference : str
        The camera whose offset is 0.
    gross_s : float
        Smallest disagreement (s) that leaves a pair of two other cameras out.

    Returns
    -------
    NetworkSolution

    Raises
    ------
    ValueError
        A camera without a pair with the reference, two pairs with the reference for one camera, or such a
        pair with a sigma that is not finite and positive.
    """
    first = [str(p[0]) for p in pairs]
    second = [str(p[1]) for p in pairs]
    d = np.array([float(p[2]) for p in pairs])
    sig = np.array([float(p[3]) for p in pairs])
    # Orient every reference pair as (reference, camera).
    for k in range(len(pairs)):
        if second[k] == reference and first[k] != reference:
            first[k], second[k], d[k] = reference, first[k], -d[k]
    cams = list(dict.fromkeys(c for c in first + second if c != reference))
    anchor: dict[str, int] = {}
    for k in range(len(pairs)):
        if first[k] == reference:
            if second[k] in anchor:
                raise ValueError(f"camera {second[k]!r} has two pairs with the reference {reference!r}")
            if not (math.isfinite(sig[k]) and sig[k] > 0):
                raise ValueError(f"pair {reference!r}-{second[k]!r}: sigma must be finite and positive")
            anchor[second[k]] = k
    lost = [c for c in cams if c not in anchor]
    if lost:
        raise ValueError(f"camera(s) {lost} have no pair with the reference {reference!r}")
    col = {c: n for n, c in enumerate(cams)}
    A = np.zeros((len(pairs), len(cams)))
    for k in range(len(pairs)):
        A[k, col[second[k]]] += 1.0
        if first[k] != reference:
            A[k, col[first[k]]] -= 1.0
    used = np.ones(len(pairs), dtype=bool)
    for k in range(len(pairs)):
        if first[k] == reference:
            continue
        ki, kj = anchor[first[k]], anchor[second[k]]
        if not (math.isfinite(sig[k]) and sig[k] > 0 and math.isfinite(d[k])):
            used[k] = False
            continue
        misfit = abs(d[k] - (d[kj] - d[ki]))
        used[k] = misfit <= max(float(gross_s), 5.0 * math.sqrt(sig[k] ** 2 + sig[ki] ** 2 + sig[kj] ** 2))
    w = 1.0 / sig[used]
    Aw = A[used] * w[:, None]
    o, *_ = np.linalg.lstsq(Aw, d[used] * w, rcond=None)
    residual = np.where(np.isfinite(d), d - A @ o, np.nan)
    dof = int(used.sum()) - len(cams)
    chi2 = float(np.sum((residual[used] * w) ** 2))
    birge = math.sqrt(chi2 / dof) if dof > 0 else 1.0
    cov = np.linalg.inv(Aw.T @ Aw)
    sigma = np.sqrt(np.diag(cov)) * max(1.0, birge)
    return NetworkSolution(
        offsets_s={c: float(o[col[c]]) for c in cams},
        sigma_s={c: float(sigma[col[c]]) for c in cams},
        used=used,
        residual_s=residual,
        birge_ratio=birge,
    )


def _network_adjust(
    pair_inputs: tuple,
    pair_kw: dict,
    reference: str,
    cameras: list[str],
    offsets_s: dict[str, float],
    uncertainty_s: dict[str, float],
    fps: Mapping[str, float],
    source: str,
) -> dict:
    """Synchronise every pair of non-reference cameras and replace ``offsets_s`` (in place) by the network
    solution; returns ``SyncResult.network``. The pairs' own warnings are kept in it, not issued; a pair that
    cannot be synchronised (``SyncError``) is recorded and left out.

    ``uncertainty_s`` stays that of each camera's pair with the reference: the pairs share each camera's
    tracks, so the least-squares sigma, which takes them as independent, overstates the gain (on 30 simulated
    trials of 3-6 cameras it gave errors of up to 4.9 of its sigmas; the reference pairs' sigma up to 3.8).
    The network's own sigma is reported as ``network["sigma_s"]``."""
    if not all(math.isfinite(uncertainty_s[c]) and uncertainty_s[c] > 0 for c in cameras):
        return {}
    filtered, calibrations = pair_inputs
    pairs = [(reference, cam, offsets_s[cam], uncertainty_s[cam]) for cam in cameras]
    notes: list[list[str]] = [[] for _ in cameras]
    for first, second in itertools.combinations(cameras, 2):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                res = estimate_offsets(
                    {first: filtered[first], second: filtered[second]},
                    calibrations,
                    reference=first,
                    source=f"{source} (pair {first!r}-{second!r})",
                    **pair_kw,
                )
                pairs.append((first, second, res.offsets_s[second], res.uncertainty_s[second]))
                notes.append([str(w.message) for w in caught])
            except SyncError as exc:
                pairs.append((first, second, math.nan, math.nan))
                notes.append([f"not synchronised: {exc}"])
    sol = network_offsets(pairs, reference=reference, gross_s=_NETWORK_GROSS_FRAMES / float(fps[reference]))
    fps_ref = float(fps[reference])
    for k, (first, second, d, _) in enumerate(pairs):
        if first != reference and math.isfinite(d) and not sol.used[k]:
            warnings.warn(
                f"{source}: cameras {first!r} and {second!r} synchronised with each other are "
                f"{abs(sol.residual_s[k]) * fps_ref:.3f} reference frames off what their pairs with the "
                "reference give: that pair is left out of the network",
                UserWarning,
                stacklevel=3,
            )
    reference_pairs = dict(offsets_s)
    offsets_s.update(sol.offsets_s)
    return {
        "pairs": [
            {
                "cameras": [first, second],
                "offset_s": d,
                "sigma_s": sd,
                "residual_s": float(sol.residual_s[k]),
                "used": bool(sol.used[k]),
                "warnings": notes[k],
            }
            for k, (first, second, d, sd) in enumerate(pairs)
        ],
        "birge_ratio": sol.birge_ratio,
        "sigma_s": sol.sigma_s,
        "reference_pairs_offsets_s": reference_pairs,
    }


# ----------------------------------------------------------------------------------------------------------
# shared machinery


def _overlap_range_s(
    filtered: Mapping[str, pd.DataFrame], reference: str, cameras: list[str], min_overlap_s: float, fps: float
) -> float:
    """The largest ``|t0_cam - t0_ref|`` (s) at which some camera's record still overlaps the reference's by
    ``min_overlap_s`` (at least one reference frame)."""

    def span(df: pd.DataFrame) -> tuple[float, float]:
        t = df["time_s"].to_numpy(float) if len(df) else np.zeros(1)
        return float(np.nanmin(t)), float(np.nanmax(t))

    r0, r1 = span(filtered[reference])
    widest = 1.0 / fps
    for cam in cameras:
        c0, c1 = span(filtered[cam])
        # camera time tau shows the scene at reference time tau + lag
        widest = max(widest, abs(r0 - c1 + min_overlap_s), abs(r1 - c0 - min_overlap_s))
    return widest


class _NoVerticalMotion(Exception):
    pass


@dataclass
class _Context:
    reference: str
    fps_ref: float
    search_s: float
    min_overlap_s: float
    cap_px: float
    block_s: float
    cutoff_hz: float
    edge_trim_s: float
    n_bootstrap: int
    seed: int
    source: str


class _Pair:
    """The reference and one camera: reference samples at its frame times, lagged sampling of the camera."""

    def __init__(
        self,
        ctx: _Context,
        ref_df: pd.DataFrame,
        cam_df: pd.DataFrame,
        cam: str,
        fps_cam: float,
        markers: list[str],
        calibrations: Mapping[str, np.ndarray] | None,
    ) -> None:
        self.ctx = ctx
        self.cam = cam
        self.fps_cam = fps_cam
        self.markers = markers
        self.cam_df = cam_df
        self.ref_df = ref_df
        t = ref_df["time_s"].to_numpy(float)
        k0 = math.ceil(np.nanmin(t) * ctx.fps_ref - 1e-6)
        k1 = math.floor(np.nanmax(t) * ctx.fps_ref + 1e-6)
        self.rate = ctx.fps_ref * _REF_PER_FRAME  # reference samples per second
        self.t_ref = np.arange(k0 * _REF_PER_FRAME, k1 * _REF_PER_FRAME + 1) / self.rate  # (T,) s
        self.ref_px = _sample_observed(ref_df, self.t_ref, markers)  # (T, M, 2)
        self.ref_px[~_inner_mask(ref_df, markers, self.t_ref, ctx.edge_trim_s)] = np.nan
        self.step_s = _COARSE_STEP_FRAMES / max(ctx.fps_ref, fps_cam)
        n = int(math.floor(ctx.search_s / self.step_s))
        self.coarse_lags = np.arange(-n, n + 1) * self.step_s
        self.L2 = None
        if calibrations is not None:
            self.L2 = np.stack(
                [np.asarray(calibrations[ctx.reference], float), np.asarray(calibrations[cam], float)]
            )
        self._ref_z: np.ndarray | None = None  # detrended, normalised reference v (xcorr)
        self._cache: dict[bytes, np.ndarray] = {}
        self.cap_px = (
            ctx.cap_px
        )  # raised by the geometric search to the data's residual scale  # multi-lag samplings of the camera

    def cam_px(
        self, lags_s: np.ndarray, perm: np.ndarray | None = None, drifts: np.ndarray | None = None
    ) -> np.ndarray:
        """Camera pixels at its clock times ``(t_ref - lag) / (1 + drift)``: (K, T, M, 2), markers reordered
        by ``perm``; ``drifts`` (K,) or None (no drift)."""
        lags_s = np.atleast_1d(np.asarray(lags_s, float))
        scale = np.ones_like(lags_s) if drifts is None else 1.0 + np.broadcast_to(drifts, lags_s.shape)
        key = lags_s.tobytes() + (b"" if drifts is None else scale.tobytes())
        if key in self._cache:  # the label assignments of a camera share one sampling
            px = self._cache[key]
        else:
            times = ((self.t_ref[None, :] - lags_s[:, None]) / scale[:, None]).ravel()
            px = _sample_observed(self.cam_df, times, self.markers)
            px[~_inner_mask(self.cam_df, self.markers, times, self.ctx.edge_trim_s)] = np.nan
            px = px.reshape(lags_s.size, self.t_ref.size, len(self.markers), 2)
            if lags_s.size > 1:
                if len(self._cache) >= 16:
                    self._cache.clear()
                self._cache[key] = px
        return px if perm is None else px[:, :, perm]

    def residuals(self, lags_s: np.ndarray, perm: np.ndarray, drifts: np.ndarray | None = None) -> np.ndarray:
        """Per-pair RMS reprojection residual (px) of two-camera triangulation: (K, T, M), NaN = unpaired.

        ``perm`` (M,) relabels the camera's markers; (P, M) gives P candidate relabellings, of which each
        sample (lag, time) takes the one that fits best (:meth:`best_residuals`).
        """
        perm = np.asarray(perm)
        if perm.ndim == 2:
            return self.best_residuals(lags_s, perm, drifts)[0]
        lags_s = np.atleast_1d(np.asarray(lags_s, float))
        if drifts is not None:
            drifts = np.broadcast_to(np.asarray(drifts, float), lags_s.shape)
        out = np.empty((lags_s.size, self.t_ref.size, len(self.markers)))
        chunk = max(1, 200_000 // max(1, self.t_ref.size * len(self.markers)))
        for i in range(0, lags_s.size, chunk):
            d = None if drifts is None else drifts[i : i + chunk]
            out[i : i + chunk] = _pair_residuals(
                self.L2, self.ref_px, self.cam_px(lags_s[i : i + chunk], perm, d)
            )
        return out

    def best_residuals(
        self, lags_s: np.ndarray, perms: np.ndarray, drifts: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (K, T, M) under the relabelling of ``perms`` (P, M) that fits each sample best, and its
        index (K, T).

        For labels that mean nothing in themselves (the two ends of a rod), which a camera's labeller may
        exchange wherever it loses them (the ends merge in a view along the rod): the best fit per sample is
        the sum over the markers of the capped squared residual, an unpaired marker costing the cap; ties
        go to the first relabelling.
        """
        rs = np.stack([self.residuals(lags_s, p, drifts) for p in perms])  # (P, K, T, M)
        valid = np.isfinite(rs)
        cap2 = self.cap_px**2
        cost = np.where(valid, np.minimum(np.where(valid, rs, 0.0) ** 2, cap2), cap2).sum(axis=-1)
        choice = np.argmin(cost, axis=0)  # (K, T)
        return np.take_along_axis(rs, choice[None, ..., None], axis=0)[0], choice

    def geometric_terms(
        self, lags_s: np.ndarray, perm: np.ndarray, r: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame sums of capped squared residuals and pair counts: (K, T) each (``r``: residuals)."""
        r = self.residuals(lags_s, perm) if r is None else r
        valid = np.isfinite(r)
        s = np.where(valid, np.minimum(np.where(valid, r, 0.0) ** 2, self.cap_px**2), 0.0)
        return s.sum(axis=2), valid.sum(axis=2)

    def allowed(self, counts: np.ndarray) -> np.ndarray:
        """Lags with enough overlap: (K,) bool from per-frame counts (K, T)."""
        overlap_s = (counts > 0).sum(axis=1) / self.rate
        return (overlap_s >= self.ctx.min_overlap_s) & (counts.sum(axis=1) >= _MIN_PAIRS)

    def no_overlap_error(self, counts: np.ndarray) -> SyncError:
        overlap_s = (counts > 0).sum(axis=1) / self.rate
        best = float(overlap_s.max()) if overlap_s.size else 0.0
        return SyncError(
            f"{self.ctx.source}: cameras {self.ctx.reference!r} and {self.cam!r} see common markers for at "
            f"most {best:.2f} s at any offset within +-{self.ctx.search_s:g} s; need min_overlap_s="
            f"{self.ctx.min_overlap_s:g} s (check the trial, the marker labels or search_s)"
        )


def _flag_filled(df: pd.DataFrame, trim_s: float) -> pd.DataFrame:
    """Copy of a filtered table with ``_filled`` = 1.0 within ``trim_s`` of a gap-filled sample, else 0.0.

    The margin is the one kept from segment ends (``edge_trim_frames``): next to a gap the filter is as
    unreliable as at an end, and a gap where two blobs merged is flanked by frames whose centroids the
    neighbouring blob already pulls.
    """
    if "filled" not in df.columns or not df["filled"].any():
        return df
    flag = np.zeros(len(df))
    for _, idx in df.groupby(["marker", "segment"], sort=False).indices.items():
        t = df["time_s"].to_numpy(float)[idx]
        f = df["filled"].to_numpy(bool)[idx]
        if not f.any():
            continue
        order = np.argsort(t, kind="stable")
        ts, fs = t[order], f[order]
        dt = float(np.median(np.diff(ts))) if ts.size > 1 else 1.0
        w = max(0, int(round(trim_s / dt))) if dt > 0 else 0
        near = np.convolve(fs.astype(float), np.ones(2 * w + 1), mode="same") > 0
        flag[idx[order]] = near.astype(float)
    return df.assign(_filled=flag)


def _sample_observed(df: pd.DataFrame, times_s: np.ndarray, markers: list[str]) -> np.ndarray:
    """``u_px, v_px`` at camera-clock ``times_s`` (T, M, 2); NaN where the value leans on gap-filled samples.

    A gap filled by PCHIP (``filled``, see :mod:`kinesync.filtering`) is invented motion: through a foot
    whose blob merged with another for a few frames it is off by px and would bias the offset. A time whose
    interpolation interval touches a flagged sample is therefore not used (column ``_filled``, added by
    :func:`_flag_filled` unless ``use_filled``).
    """
    if "_filled" not in df.columns:
        return sample_tracks(df, times_s, markers=markers)
    px = sample_tracks(df, times_s, markers=markers, columns=("u_px", "v_px", "_filled"))
    uv = px[..., :2]
    uv[px[..., 2] > 0] = np.nan
    return uv


def _inner_mask(df: pd.DataFrame, markers: list[str], times_s: np.ndarray, trim_s: float) -> np.ndarray:
    """(T, M) bool: ``times_s`` at least ``trim_s`` inside a segment of each marker (filter end effects)."""
    out = np.zeros((times_s.size, len(markers)), dtype=bool)
    if trim_s <= 0:
        out[:] = True
        return out
    spans = df.groupby(["marker", "segment"], sort=False)["time_s"].agg(["min", "max"])
    for i, m in enumerate(markers):
        if m not in spans.index.get_level_values(0):
            continue
        for lo, hi in spans.loc[m].itertuples(index=False):
            out[:, i] |= (times_s >= lo + trim_s) & (times_s <= hi - trim_s)
    return out


def _undistorted(
    filtered: Mapping[str, pd.DataFrame], calibrations: Mapping[str, Any] | None
) -> tuple[dict[str, pd.DataFrame], dict[str, np.ndarray] | None]:
    """Split calibrations into DLT coefficients; undistort the tracks of cameras with a lens model.

    A calibration is an array (11,) or an object with ``coefficients`` (11,) and ``distortion`` (dict, as
    :class:`kinesync.dlt.CalibrationResult`). Undistorting the dense samples before interpolation equals
    undistorting the interpolated pixels to well below the noise (a smooth map; samples 1/101 frame apart).
    """
    out = dict(filtered)
    if calibrations is None:
        return out, None
    coefficients = {}
    for cam, cal in calibrations.items():
        coefficients[cam] = np.asarray(getattr(cal, "coefficients", cal), dtype=float)
        distortion = getattr(cal, "distortion", None) or {}
        if distortion and cam in out:
            df = out[cam].copy()
            for u, v in (("u_px", "v_px"), ("u_unfiltered_px", "v_unfiltered_px")):
                if u in df.columns and v in df.columns:
                    uv = undistort_pixels(df[[u, v]].to_numpy(dtype=float), distortion)
                    df[u], df[v] = uv[:, 0], uv[:, 1]
            out[cam] = df
    return out, coefficients


def _check_calibrations(
    calibrations: Mapping[str, np.ndarray] | None, cameras: list[str], source: str
) -> None:
    if calibrations is None:
        raise SyncError(f"{source}: DLT calibrations are required (geometric sync or label swaps)")
    for cam in cameras:
        if cam not in calibrations:
            raise SyncError(f"{source}: no DLT calibration for camera {cam!r}")
        L = np.asarray(calibrations[cam], float)
        if L.shape != (11,) or not np.isfinite(L).all():
            raise SyncError(f"{source}: DLT calibration of camera {cam!r} must be 11 finite numbers")


def _pair_residuals(L2: np.ndarray, ref_px: np.ndarray, cam_px: np.ndarray) -> np.ndarray:
    """RMS over the two cameras of the reprojection distance (px) after triangulation: (K, T, M)."""
    a = np.broadcast_to(ref_px, cam_px.shape)
    valid = np.isfinite(a).all(axis=-1) & np.isfinite(cam_px).all(axis=-1)
    r = np.full(valid.shape, np.nan)
    if valid.any():
        pix = np.stack([a[valid], cam_px[valid]])  # (2, n, 2)
        points = triangulate(L2, pix)
        e2 = ((project(L2[0], points) - pix[0]) ** 2).sum(axis=1)
        e2 += ((project(L2[1], points) - pix[1]) ** 2).sum(axis=1)
        r[valid] = np.sqrt(e2 / 2.0)
    return r


def _assignments(
    markers: list[str],
    swap_pairs: Sequence[tuple[str, str]],
    label_groups: Sequence[Sequence[str]] = (),
) -> list[tuple[np.ndarray, list]]:
    """Every label assignment to try: (permutation of marker indices, the swaps that make it).

    Each pair of ``swap_pairs`` and each list of ``label_groups`` is a group of labels that may be permuted
    (a pair: kept or exchanged; a group: all its permutations); groups that share a label or have fewer than
    two markers present are merged or dropped. The identity comes first. ``perm[i]`` is the index of the
    camera's marker whose data belongs to label ``i``; the swaps, applied one after another by
    :func:`kinesync.reconstruct.apply_swaps`, relabel the camera's table the same way.
    """
    index = {m: i for i, m in enumerate(markers)}
    groups: list[list[str]] = []
    for grp in [*swap_pairs, *label_groups]:
        members = list(dict.fromkeys(m for m in grp if m in index))
        if len(members) < 2:
            continue
        overlapping = [g for g in groups if set(g) & set(members)]
        for g in overlapping:
            groups.remove(g)
            members = list(dict.fromkeys([*g, *members]))
        groups.append(members)
    out = []
    for choice in itertools.product(*(itertools.permutations(g) for g in groups)):
        data_of = np.arange(len(markers))
        used: list[tuple[str, str]] = []
        for grp, target in zip(groups, choice, strict=True):
            for label, source in zip(grp, target, strict=True):
                i, want = index[label], index[source]
                if data_of[i] != want:
                    j = int(np.flatnonzero(data_of == want)[0])
                    data_of[i], data_of[j] = data_of[j], data_of[i]
                    used.append((label, markers[j]))
        out.append((data_of, used))
    return out


#: Pairs whose residual at the fine optimum exceeds this many times the median of all pairs are outliers.
#: The residuals are far from identically distributed: on clean rendered walks (model and recorded, 2-3
#: cameras) the fast foot markers reach 10-21x the median of all pairs at the true offset (the trunk ones
#: 2-5x), so 10x (the threshold of a half-normal) would drop the pairs that carry most of the timing;
#: mislabelled or mismatched blobs reach 50-400x.
_OUTLIER_FACTOR = 30.0


def _fine_offsets(step_s: float) -> np.ndarray:
    """Offsets (s) of the fine grid around a centre: +- one coarse step, ``2 _FINE_HALF_WIDTH`` intervals."""
    return np.arange(-_FINE_HALF_WIDTH, _FINE_HALF_WIDTH + 1) * (step_s / _FINE_HALF_WIDTH)


def _assignment_name(used: list[tuple[str, str]]) -> str:
    """``"identity"`` or the swapped pairs, e.g. ``"A<->B"``."""
    return "+".join(f"{a}<->{b}" for a, b in used) or "identity"


def _second_minimum(lags: np.ndarray, cost: np.ndarray, best: int, sep_s: float) -> dict:
    """The runner-up local minimum at least ``sep_s`` from the best (ambiguity diagnostic)."""
    c = np.where(np.isfinite(cost), cost, np.inf)
    inner = (c[1:-1] <= c[:-2]) & (c[1:-1] <= c[2:]) & np.isfinite(c[1:-1])
    idx = np.flatnonzero(inner) + 1
    idx = idx[np.abs(lags[idx] - lags[best]) >= sep_s]
    if idx.size == 0:
        return {"second_min_lag_s": None, "second_min_cost_ratio": None}
    j = idx[np.argmin(c[idx])]
    ratio = c[j] / c[best] if c[best] > 0 else float("inf")
    return {"second_min_lag_s": float(lags[j]), "second_min_cost_ratio": float(ratio)}


def _bootstrap_optimum(
    lags: np.ndarray, sums: np.ndarray, counts: np.ndarray, ctx: _Context, fps: float
) -> tuple[float, int]:
    """Moving-block bootstrap of the minimiser of ``sum_t sums / sum_t counts`` over a local lag grid.

    ``sums`` and ``counts`` are (K, T) per-frame terms at the K lags. Returns (std of the minimiser in s,
    replicates used). Each replicate refines its grid minimum by a least-squares parabola over 7 points.
    """
    K, T = sums.shape
    if ctx.n_bootstrap < _MIN_REPLICATES:
        return float("nan"), 0
    block = max(1, min(T, int(round(ctx.block_s * fps))))
    n_blocks = int(math.ceil(T / block))
    rng = np.random.default_rng(ctx.seed)
    starts = rng.integers(0, T - block + 1, size=(ctx.n_bootstrap, n_blocks))
    idx = (starts[:, :, None] + np.arange(block)).reshape(ctx.n_bootstrap, -1)
    weights = np.zeros((ctx.n_bootstrap, T))
    np.add.at(weights, (np.repeat(np.arange(ctx.n_bootstrap), idx.shape[1]), idx.ravel()), 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        cost = (weights @ sums.T) / (weights @ counts.T)  # (B, K)
    cost = np.where(np.isfinite(cost), cost, np.inf)
    best = np.argmin(cost, axis=1)
    out = []
    for b in range(ctx.n_bootstrap):
        j = int(np.clip(best[b], 3, K - 4))
        x = lags[j - 3 : j + 4]
        y = cost[b, j - 3 : j + 4]
        if not np.isfinite(y).all():
            continue
        a2, a1, _ = np.polyfit(x - lags[j], y, 2)
        xm = lags[j] - a1 / (2 * a2) if a2 > 0 else lags[best[b]]
        out.append(float(np.clip(xm, lags[0], lags[-1])))
    if len(out) < _MIN_REPLICATES:
        return float("nan"), len(out)
    return float(np.std(out, ddof=1)), len(out)


# ----------------------------------------------------------------------------------------------------------
# geometric


def _estimate_geometric(
    pair: _Pair, assignments: list[tuple[np.ndarray, list]], *, per_sample: bool = False
) -> dict:
    """The geometric offset of one camera; ``per_sample``: the assignment is chosen per sample
    (``estimate_offsets(swap_per_sample=...)``), else one for the trial (the best of ``assignments``)."""
    if not per_sample:
        return _estimate_geometric_fixed(pair, assignments)
    perms = np.stack([perm for perm, _ in assignments])
    est = _estimate_geometric_fixed(pair, [(perms, [])])
    lag = np.array([est["offset_s"]])
    r, choice = pair.best_residuals(lag, perms)
    paired = np.isfinite(r[0]).any(axis=1)  # (T,) samples with a pair
    n_per = np.bincount(choice[0][paired], minlength=len(assignments))
    main = int(np.argmax(n_per))  # ties: the first (identity)
    names = [_assignment_name(used) for _, used in assignments]
    est["swapped"] = assignments[main][1]
    est["samples_per_assignment"] = {nm: int(n) for nm, n in zip(names, n_per, strict=True)}
    swap_res = {}
    for (perm, _), nm in zip(assignments, names, strict=True):
        s, n = pair.geometric_terms(lag, perm)
        swap_res[nm] = _rms(float(s.sum() / n.sum())) if n.sum() else None
    est["swap_residual_px"] = swap_res
    return est


def _estimate_geometric_fixed(pair: _Pair, assignments: list[tuple[np.ndarray, list]]) -> dict:
    ctx = pair.ctx
    lags = pair.coarse_lags
    best_per_assignment = []
    curves = []
    any_allowed = False
    last_counts = None
    # Residual scale: the smallest median pair residual over the lags (robust, needs no cap); the cap is
    # raised to 5x that scale so that data with px-level calibration residuals keep a working cost.
    resid = [pair.residuals(lags, perm) for perm, _ in assignments]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN lags
        scale = float(np.nanmin([np.nanmin(np.nanmedian(r.reshape(r.shape[0], -1), axis=1)) for r in resid]))
    if math.isfinite(scale):
        pair.cap_px = max(ctx.cap_px, 5.0 * scale)
    for (perm, used), r in zip(assignments, resid, strict=True):
        sums, counts = pair.geometric_terms(lags, perm, r)
        allowed = pair.allowed(counts)
        last_counts = counts
        with np.errstate(invalid="ignore", divide="ignore"):
            cost = np.where(allowed, sums.sum(axis=1) / counts.sum(axis=1), np.inf)
        curves.append(cost)
        if allowed.any():
            any_allowed = True
            k = int(np.argmin(cost))
            best_per_assignment.append((float(cost[k]), k, perm, used))
        else:
            best_per_assignment.append((float("inf"), -1, perm, used))
    if not any_allowed:
        raise pair.no_overlap_error(last_counts)
    order = sorted(range(len(assignments)), key=lambda i: best_per_assignment[i][0])
    cost0, k, perm, used = best_per_assignment[order[0]]
    coarse = curves[order[0]]
    centre = float(lags[k])

    def window_cost(r: np.ndarray, use: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The fine window's residuals (K, T, M) restricted to the pairs ``use`` (T, M), and its cost (K,)."""
        r = np.where(use[None], r, np.nan)
        sums, counts = pair.geometric_terms(fine, perm, r)
        with np.errstate(invalid="ignore", divide="ignore"):
            return r, np.where(pair.allowed(counts), sums.sum(axis=1) / counts.sum(axis=1), np.inf)

    for _ in range(_MAX_RECENTRE):  # slide the fine window until its minimum is inside it
        fine = centre + _fine_offsets(pair.step_s)
        r_fine = pair.residuals(fine, perm)
        # One set of pairs for the whole window (those valid at every lag in it): otherwise pairs that enter
        # or leave at the track ends make the cost jump wherever the lag crosses a camera frame.
        fixed = np.isfinite(r_fine).all(axis=0)  # (T, M)
        r_fine, fcost = window_cost(r_fine, fixed)
        j = int(np.argmin(fcost))
        if 0 < j < fine.size - 1 or abs(fine[j]) > ctx.search_s:
            break
        centre = float(fine[j])
    # Pairs far off at the optimum (> _OUTLIER_FACTOR x the median residual: a marker labelled differently in
    # the two views in some frames, a blunder) are left out of the final estimate: capped, they still pull it
    # wherever their residual dips under the cap (and the uncertainty below ignores them too).
    at = r_fine[j]
    if np.isfinite(at).any():
        far = np.isfinite(at) & (at > _OUTLIER_FACTOR * float(np.nanmedian(at)))
        if far.any() and (fixed & ~far).any():
            fixed = fixed & ~far
            r_fine, fcost = window_cost(r_fine, fixed)
            j = int(np.argmin(fcost))
    lo, hi = fine[max(j - 1, 0)], fine[min(j + 1, fine.size - 1)]

    def objective(lag: float) -> float:
        r = np.where(fixed[None], pair.residuals(np.array([lag]), perm), np.nan)
        s, n = pair.geometric_terms(np.array([lag]), perm, r)
        total = n.sum()
        return float(s.sum() / total) if total else float("inf")

    if hi > lo:
        opt = minimize_scalar(objective, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6})
        lag_opt = float(opt.x) if opt.fun <= fcost[j] else float(fine[j])
    else:
        lag_opt = float(fine[j])
    r_opt = np.where(fixed[None], pair.residuals(np.array([lag_opt]), perm), np.nan)
    s_opt, n_opt = pair.geometric_terms(np.array([lag_opt]), perm, r_opt)
    unc = _geometric_uncertainty(pair, fine, r_fine, j)
    sigma = unc.pop("sigma_s")
    notes = []
    if not math.isfinite(sigma):
        sigma = pair.step_s
        notes.append("uncertainty could not be estimated; set to the coarse grid step")
    swap_res = {_assignment_name(b[3]): _rms(b[0]) for b in best_per_assignment}
    finite = coarse[np.isfinite(coarse)]
    contrast = float(np.median(finite) / cost0) if cost0 > 0 else float("inf")
    if contrast < 2.0:
        notes.append(
            f"no clear minimum: the median cost over the search is only {contrast:.2f}x the best; "
            f"the offset may lie outside +-{ctx.search_s:g} s, or the motion does not constrain it"
        )
    curve = {
        "n_lags": int(lags.size),
        "step_s": float(pair.step_s),
        "search_s": ctx.search_s,
        "coarse_min_lag_s": float(lags[k]),
        "curvature_px2_per_s2": unc.pop("curvature_px2_per_s2"),
        "contrast": contrast,
        **_second_minimum(lags, coarse, k, 1.0 / min(ctx.fps_ref, pair.fps_cam)),
    }
    if curve["second_min_cost_ratio"] is not None and curve["second_min_cost_ratio"] < 1.5:
        notes.append(
            f"ambiguous: a second minimum at {curve['second_min_lag_s']:+.4f} s has only "
            f"{curve['second_min_cost_ratio']:.2f}x the cost of the best"
        )
    if abs(lag_opt) > ctx.search_s - pair.step_s:
        notes.append(f"optimum {lag_opt:+.4f} s is at the edge of the search range +-{ctx.search_s:g} s")
    total = int(n_opt.sum())
    residual = _rms(float(s_opt.sum() / total)) if total else None
    noise = float(
        np.median(
            [_noise_px(pair.ref_df, m, ctx.cutoff_hz, ctx.fps_ref) for m in pair.markers]
            + [_noise_px(pair.cam_df, m, ctx.cutoff_hz, pair.fps_cam) for m in pair.markers]
        )
    )
    if unc["median_residual_px"] > max(0.5, 5.0 * noise):
        notes.append(
            f"median pair residual at the optimum {unc['median_residual_px']:.2f} px is far above the "
            f"tracking noise ({noise:.2f} px): labels inconsistent between the cameras (swap_pairs?), "
            f"a poor calibration, or an offset outside +-{ctx.search_s:g} s"
        )
    return {
        "offset_s": lag_opt,
        "tracking_noise_px": noise,
        "sigma_s": sigma,
        "swapped": used,
        "residual_px": residual,
        "n_pairs": total,
        "overlap_s": float((n_opt > 0).sum() / pair.rate),
        "swap_residual_px": swap_res,
        "curve": curve,
        "cap_px": pair.cap_px,
        "uncertainty_method": "max(Gauss-Newton with N_eff = N 2 cutoff_hz / rate, moving-block bootstrap)",
        **unc,
        "warnings": notes,
    }


def _geometric_uncertainty(pair: _Pair, fine: np.ndarray, r_fine: np.ndarray, j: int) -> dict:
    """1-sigma of the geometric optimum from the per-pair residuals ``r_fine`` (K, T, M) on the fine grid.

    Only inlier pairs are used (residual <= 4x the median at the fine optimum ``j``; 99 % of a half-normal):
    capped outliers make the cost kinked and would inflate sigma to no purpose. Gauss-Newton: near the
    optimum ``J(d) ~ J0 + c2 (d - d*)^2`` (J = mean squared pair residual, one degree of freedom per pair
    for two cameras), so ``var(d*) = J0 / (N_eff c2)``; the filtered tracks carry only ``2 cutoff_hz``
    independent samples per second, so ``N_eff = N * 2 cutoff_hz / rate``. The moving-block bootstrap covers
    what that model misses; sigma is the larger of the two.
    """
    ctx = pair.ctx
    median_px = float(np.nanmedian(r_fine[j])) if np.isfinite(r_fine[j]).any() else math.nan
    inlier = np.isfinite(r_fine[j]) & (r_fine[j] <= 4.0 * median_px)
    usums, ucounts = pair.geometric_terms(
        fine, np.arange(r_fine.shape[2]), np.where(inlier[None], r_fine, np.nan)
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        ucost = np.where(ucounts.sum(axis=1) > 0, usums.sum(axis=1) / ucounts.sum(axis=1), np.inf)
    ju = int(np.argmin(ucost))
    sigma_boot, n_boot = _bootstrap_optimum(fine, usums, ucounts, ctx, pair.rate)
    jj = int(np.clip(ju, 3, fine.size - 4))
    window = ucost[jj - 3 : jj + 4]
    c2 = 0.0
    if np.isfinite(window).all():
        c2 = float(np.polyfit(fine[jj - 3 : jj + 4] - fine[jj], window, 2)[0])
    n_eff = ucounts[ju].sum() * min(1.0, 2.0 * ctx.cutoff_hz / pair.rate)
    sigma_gn = math.sqrt(ucost[ju] / (n_eff * c2)) if c2 > 0 and n_eff > 0 else math.nan
    finite = [x for x in (sigma_gn, sigma_boot) if math.isfinite(x)]
    return {
        "sigma_s": max(finite) if finite else math.nan,
        "sigma_gauss_newton_s": sigma_gn,
        "sigma_bootstrap_s": sigma_boot,
        "n_bootstrap": n_boot,
        "curvature_px2_per_s2": c2,
        "median_residual_px": median_px,
        "n_outlier_pairs": int(np.isfinite(r_fine[j]).sum() - inlier.sum()),
    }


def _rms(mean_sq: float) -> float | None:
    return float(math.sqrt(mean_sq)) if math.isfinite(mean_sq) else None


def _decide_swap(pair: _Pair, assignments: list, lag_per_assignment: list[float]) -> tuple[int, dict]:
    """Index of the assignment with the lowest reconstruction residual at its own lag, and the residuals."""
    if len(assignments) == 1 or pair.L2 is None:
        return 0, {}
    res = []
    for (perm, _), lag in zip(assignments, lag_per_assignment, strict=True):
        s, n = pair.geometric_terms(np.array([lag]), perm)
        res.append(float(s.sum() / n.sum()) if n.sum() else float("inf"))
    names = [_assignment_name(used) for _, used in assignments]
    return int(np.argmin(res)), {nm: _rms(r) for nm, r in zip(names, res, strict=True)}


# ----------------------------------------------------------------------------------------------------------
# joint (offset, drift) refinement


def _refine_drift(pair: _Pair, perm: np.ndarray, est: dict, max_drift: float) -> dict:
    """Refine ``(t0, drift)`` of one camera on the geometric cost, starting from the zero-drift offset.

    Parametrised as ``(a, drift)`` with ``t0 = a - tau_mid drift`` (``tau_mid``: middle of the camera's
    record, camera clock): a drift then turns the camera's time axis about the instant the zero-drift
    search aligned best, which keeps ``a`` and ``drift`` nearly uncorrelated. The cost uses one set of
    (frame, marker) pairs (those valid over the whole search box) so that it has no jumps. Returns the
    entries that replace the zero-drift ones in the estimate: ``offset_s``, ``sigma_s``, ``drift``,
    ``residual_px`` and the ``drift_fit`` diagnostics.
    """
    ctx = pair.ctx
    t_cam = pair.cam_df["time_s"].to_numpy(float)
    tau_mid = 0.5 * (float(np.nanmin(t_cam)) + float(np.nanmax(t_cam)))
    lag0 = float(est["offset_s"])
    a0 = lag0
    half_a = pair.step_s

    def t0_of(a: np.ndarray, d: np.ndarray) -> np.ndarray:
        return a - tau_mid * d

    corners_a = np.array([a0 - half_a, a0 - half_a, a0 + half_a, a0 + half_a, a0])
    corners_d = np.array([-max_drift, max_drift, -max_drift, max_drift, 0.0])
    r_c = pair.residuals(t0_of(corners_a, corners_d), perm, corners_d)
    fixed = np.isfinite(r_c).all(axis=0)  # (T, M)
    if fixed.sum() < _MIN_PAIRS:
        raise SyncError(
            f"{ctx.source}: camera {pair.cam!r}: too few (frame, marker) pairs ({int(fixed.sum())}) stay "
            f"paired over drifts of +-{max_drift:g}; lower max_drift or record longer overlaps"
        )

    def cost(a: np.ndarray, d: np.ndarray) -> np.ndarray:
        r = np.where(fixed[None], pair.residuals(t0_of(a, d), perm, d), np.nan)
        sums, counts = pair.geometric_terms(np.atleast_1d(a), perm, r)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(counts.sum(axis=1) > 0, sums.sum(axis=1) / counts.sum(axis=1), np.inf)

    # coarse grid over the whole box, then a finer grid around its minimum fitted by a 2D quadratic (which
    # gives the optimum and the curvature at once); every grid is one vectorised evaluation
    n_a, n_d = 21, 21
    ga, gd = np.meshgrid(a0 + np.linspace(-half_a, half_a, n_a), np.linspace(-max_drift, max_drift, n_d))
    grid = cost(ga.ravel(), gd.ravel())
    i = int(np.argmin(grid))
    a_c, d_c = float(ga.ravel()[i]), float(gd.ravel()[i])
    sa, sd = half_a / (n_a - 1), max_drift / (n_d - 1)  # fine spacing: half a coarse step each
    hess = np.full((2, 2), np.nan)
    a_opt, d_opt = a_c, d_c
    for _ in range(3):
        x, y = np.meshgrid(np.arange(-4, 5, dtype=float), np.arange(-4, 5, dtype=float))
        x, y = x.ravel(), y.ravel()
        fine = cost(a_c + x * sa, d_c + y * sd)
        ok = np.isfinite(fine)
        j = int(np.argmin(np.where(ok, fine, np.inf)))
        a_opt, d_opt = a_c + x[j] * sa, d_c + y[j] * sd
        if ok.sum() < 12:
            break
        design = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1)[ok]
        c = np.linalg.lstsq(design, fine[ok], rcond=None)[0]
        h_s = np.array([[2 * c[3], c[4]], [c[4], 2 * c[5]]])
        if np.linalg.det(h_s) <= 0 or h_s[0, 0] <= 0:
            break
        xy = -np.linalg.solve(h_s, c[1:3])
        scales = np.array([sa, sd])
        hess = h_s / np.outer(scales, scales)
        if np.abs(xy).max() <= 4.0:
            cand = float(cost(np.array([a_c + xy[0] * sa]), np.array([d_c + xy[1] * sd]))[0])
            if cand <= fine[j]:
                a_opt, d_opt = a_c + xy[0] * sa, d_c + xy[1] * sd
            break
        a_c, d_c = a_opt, d_opt  # minimum outside the fine window: move it there and fit again
    d_opt = float(np.clip(d_opt, -max_drift, max_drift))
    j_opt = float(cost(np.array([a_opt]), np.array([d_opt]))[0])
    j_zero = float(cost(np.array([lag0]), np.array([0.0]))[0])
    # Gauss-Newton covariance: J ~ J0 + 1/2 dx' H dx, var = 2 J0 / N_eff H^-1 (one dof per pair).
    n_eff = float(fixed.sum()) * min(1.0, 2.0 * ctx.cutoff_hz / pair.rate)
    jac = np.array([[1.0, -tau_mid], [0.0, 1.0]])  # (a, d) -> (t0, d)
    sigma_t0 = sigma_d = math.nan
    if np.isfinite(hess).all() and np.linalg.det(hess) > 0 and hess[0, 0] > 0:
        cov = jac @ (2.0 * j_opt / n_eff * np.linalg.inv(hess)) @ jac.T
        sigma_t0, sigma_d = float(math.sqrt(max(cov[0, 0], 0.0))), float(math.sqrt(max(cov[1, 1], 0.0)))
    notes = list(est.get("warnings", []))
    if abs(d_opt) > 0.95 * max_drift:
        notes.append(f"drift {d_opt:+.5f} is at the edge of the search range +-{max_drift:g}")
    t0 = float(t0_of(np.array(a_opt), np.array(d_opt)))
    sigma = max(float(est["sigma_s"]), sigma_t0) if math.isfinite(sigma_t0) else float(est["sigma_s"])
    return {
        "offset_s": t0,
        "sigma_s": sigma,
        "drift": d_opt,
        "residual_px": _rms(j_opt),
        "warnings": notes,
        "drift_fit": {
            "max_drift": max_drift,
            "pivot_time_s": tau_mid,
            "offset_without_drift_s": lag0,
            "residual_without_drift_px": _rms(j_zero),
            "residual_with_drift_px": _rms(j_opt),
            "sigma_drift": sigma_d,
            "sigma_offset_s": sigma_t0,
            "n_pairs": int(fixed.sum()),
        },
    }


# ----------------------------------------------------------------------------------------------------------
# xcorr


def _detrend_v(df: pd.DataFrame, markers: list[str], times_s: np.ndarray, v_px: np.ndarray) -> np.ndarray:
    """Remove each marker's line ``v = a + b t`` (fitted to its whole dense track); scale to unit SD.

    The line takes away the perspective drift of a walker crossing the view, which differs between cameras
    at different heights and would otherwise dominate the correlation. ``v_px`` is (..., M) at ``times_s``
    (...,) on the camera's clock.
    """
    out = np.full(v_px.shape, np.nan)
    for i, m in enumerate(markers):
        rows = df[df["marker"] == m]
        t = rows["time_s"].to_numpy(float)
        v = rows["v_px"].to_numpy(float)
        ok = np.isfinite(t) & np.isfinite(v)
        if ok.sum() < 3:
            continue
        b, a = np.polyfit(t[ok] - t[ok].mean(), v[ok], 1)
        sd = float(np.std(v[ok] - (a + b * (t[ok] - t[ok].mean()))))
        if sd > 1e-9:
            out[..., i] = (v_px[..., i] - (a + b * (times_s - t[ok].mean()))) / sd
    return out


def _xcorr_terms(
    pair: _Pair, lags: np.ndarray, perm: np.ndarray, *, biased: bool, fixed: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame sums of products of normalised vertical coordinates, and counts: (K, T) each.

    The pooled correlation at a lag is ``sum(products) / sum(counts)``. ``biased=False``: each marker is
    de-meaned and normalised again over its own overlap at each lag (the textbook normalised correlation,
    used to refine). ``biased=True``: the whole-track normalisation is kept and the counts are those of the
    reference (as in the biased correlation estimate), so that lags with a short overlap cannot win by
    chance (used for the coarse search). ``fixed``: use only the (frame, marker) pairs valid at every lag,
    so that the curve has no jumps where pairs enter or leave at the track ends (refinement).
    """
    if pair._ref_z is None:
        pair._ref_z = _detrend_v(pair.ref_df, pair.markers, pair.t_ref, pair.ref_px[..., 1])
    times = pair.t_ref[None, :] - lags[:, None]  # (K, T) camera clock
    cam_markers = [pair.markers[i] for i in perm]
    b = _detrend_v(pair.cam_df, cam_markers, times, pair.cam_px(lags, perm)[..., 1])
    a = np.broadcast_to(pair._ref_z[None], b.shape)
    valid = np.isfinite(a) & np.isfinite(b)
    if fixed:
        valid &= valid.all(axis=0, keepdims=True)
    if biased:
        p = np.where(valid, np.nan_to_num(a) * np.nan_to_num(b), 0.0)
        return p.sum(axis=2), valid.sum(axis=2)
    n = valid.sum(axis=1, keepdims=True)  # (K, 1, M)
    with np.errstate(invalid="ignore", divide="ignore"):
        az = np.where(valid, a, 0.0)
        bz = np.where(valid, b, 0.0)
        az = np.where(valid, az - az.sum(axis=1, keepdims=True) / n, 0.0)
        bz = np.where(valid, bz - bz.sum(axis=1, keepdims=True) / n, 0.0)
        sa = np.sqrt((az**2).sum(axis=1, keepdims=True) / n)
        sb = np.sqrt((bz**2).sum(axis=1, keepdims=True) / n)
        ok = (n >= 3) & (sa > 1e-9) & (sb > 1e-9)
        p = np.where(valid & ok, az * bz / (sa * sb), 0.0)
    return p.sum(axis=2), (valid & ok).sum(axis=2)


def _estimate_xcorr(pair: _Pair, assignments: list[tuple[np.ndarray, list]]) -> dict:
    ctx = pair.ctx
    lags = pair.coarse_lags
    per = []
    for perm, used in assignments:
        prod, counts = _xcorr_terms(pair, lags, perm, biased=True)
        allowed = pair.allowed(counts)
        if not allowed.any():
            raise pair.no_overlap_error(counts)
        n_ref = max(int(np.isfinite(pair.ref_px[..., 1]).sum()), 1)
        corr = np.where(allowed, prod.sum(axis=1) / n_ref, -np.inf)
        k = int(np.argmax(corr))
        # The refinement's (unbiased) correlation may peak a little away from the coarse (biased) one:
        # slide the fine window until its maximum is inside it.
        centre = float(lags[k])
        for _ in range(_MAX_RECENTRE):
            fine = centre + _fine_offsets(pair.step_s)
            fprod, fcounts = _xcorr_terms(pair, fine, perm, biased=False, fixed=True)
            with np.errstate(invalid="ignore", divide="ignore"):
                fcorr = np.where(pair.allowed(fcounts), fprod.sum(axis=1) / fcounts.sum(axis=1), -np.inf)
            j = int(np.argmax(fcorr))
            if 0 < j < fine.size - 1 or abs(fine[j]) > ctx.search_s:
                break
            centre = float(fine[j])
        lag = float(fine[j])
        if 0 < j < fine.size - 1 and np.isfinite(fcorr[j - 1 : j + 2]).all():
            y0, y1, y2 = fcorr[j - 1 : j + 2]
            den = y0 - 2 * y1 + y2
            if den < 0:
                lag += 0.5 * (y0 - y2) / den * (fine[1] - fine[0])
        sigma, n_boot = _bootstrap_optimum(fine, -fprod, fcounts, ctx, pair.rate)
        curve = {
            "n_lags": int(lags.size),
            "step_s": float(pair.step_s),
            "max_correlation": float(fcorr[j]),
            **_second_minimum(lags, 1.0 - corr, k, 1.0 / min(ctx.fps_ref, pair.fps_cam)),
        }
        per.append((lag, sigma, n_boot, used, curve, int(fcounts[j].sum())))
    i, swap_res = _decide_swap(pair, assignments, [p[0] for p in per])
    lag, sigma, n_boot, used, curve, n_pairs = per[i]
    notes = []
    if not math.isfinite(sigma):
        sigma = pair.step_s
        notes.append("bootstrap failed; uncertainty set to the coarse grid step")
    res = _geometric_residual(pair, assignments[i][0], lag)
    return {
        "offset_s": lag,
        "sigma_s": sigma,
        "swapped": used,
        "residual_px": res,
        "n_pairs": n_pairs,
        "swap_residual_px": swap_res,
        "curve": curve,
        "uncertainty_method": (
            f"moving-block bootstrap ({n_boot} replicates, blocks of {ctx.block_s:g} s); noise only, "
            "it cannot see the bias from the views' different vertical coordinates"
        ),
        "warnings": notes,
    }


def _geometric_residual(pair: _Pair, perm: np.ndarray, lag: float) -> float | None:
    if pair.L2 is None:
        return None
    s, n = pair.geometric_terms(np.array([lag]), perm)
    return _rms(float(s.sum() / n.sum())) if n.sum() else None


# ----------------------------------------------------------------------------------------------------------
# peak


def _marker_v(df: pd.DataFrame, marker: str) -> tuple[np.ndarray, np.ndarray]:
    rows = df[df["marker"] == marker]
    rows = rows[np.isfinite(rows["v_px"].to_numpy(float))].sort_values("time_s")
    return rows["time_s"].to_numpy(float), rows["v_px"].to_numpy(float)


def _choose_peak_marker(
    filtered: Mapping[str, pd.DataFrame],
    cameras: list[str],
    markers: Sequence[str],
    peak_marker: str | None,
    source: str,
) -> str:
    seen = [m for m in markers if all((filtered[c]["marker"] == m).any() for c in cameras)]
    if peak_marker is not None:
        if peak_marker not in seen:
            raise SyncError(f"{source}: peak marker {peak_marker!r} is not seen by every camera")
        return peak_marker
    if not seen:
        raise SyncError(f"{source}: no marker is seen by every camera (requested: {', '.join(markers)})")
    ref = filtered[cameras[0]]
    ranges = (
        ref[ref["marker"].isin(seen)].groupby("marker")["v_px"].agg(lambda v: np.nanmax(v) - np.nanmin(v))
    )
    return str(ranges.idxmax())


def _check_vertical_range(
    filtered: Mapping[str, pd.DataFrame], cameras: list[str], marker: str, min_range_px: float, source: str
) -> None:
    for cam in cameras:
        _, v = _marker_v(filtered[cam], marker)
        rng = float(np.ptp(v)) if v.size else 0.0
        if rng < min_range_px:
            raise _NoVerticalMotion(
                f"marker {marker!r} moves only {rng:.2f} px vertically in camera {cam!r} "
                f"(< min_vertical_range_px={min_range_px:g})"
            )


def _noise_px(df: pd.DataFrame, marker: str, cutoff_hz: float, fps: float) -> float:
    """Centroid noise (px) of a marker's v: SD of unfiltered - filtered at the frames, scaled to the band."""
    if "v_unfiltered_px" not in df.columns:
        return 0.1
    rows = df[(df["marker"] == marker) & np.isclose(df["frame"] % 1.0, 0.0)]
    d = (rows["v_unfiltered_px"] - rows["v_px"]).to_numpy(float)
    d = d[np.isfinite(d)]
    if d.size < 5:
        return 0.1
    removed = max(1e-3, 1.0 - 2.0 * min(cutoff_hz, fps / 2) / fps)  # fraction of the noise band removed
    return float(np.std(d) / math.sqrt(removed))


def _peak_time(
    t: np.ndarray, v: np.ndarray, fps: float, cutoff_hz: float, sigma_v: float
) -> tuple[float, float, int]:
    """Time (s, camera clock) of the smallest v, its noise-only 1-sigma, and the number of similar maxima."""
    i = int(np.argmin(v))
    tp = float(t[i])
    if 0 < i < v.size - 1:
        y0, y1, y2 = v[i - 1 : i + 2]
        den = y0 - 2 * y1 + y2
        if den > 0:
            tp += 0.5 * (y0 - y2) / den * (t[i + 1] - t[i - 1]) / 2
    # curvature at the peak over +- a quarter frame, and the derivative-noise of the filtered track
    h = max(1, int(round(0.25 / fps / max(np.median(np.diff(t)), 1e-12))))
    lo, hi = max(i - h, 0), min(i + h, v.size - 1)
    if hi - lo >= 2:
        curv = abs(np.polyfit(t[lo : hi + 1] - t[i], v[lo : hi + 1], 2)[0] * 2)
    else:
        curv = 0.0
    fc = min(cutoff_hz, fps / 2)
    sigma_dv = sigma_v * math.sqrt(2 * fc / fps) * 2 * math.pi * fc / math.sqrt(3)  # px/s
    sigma_t = sigma_dv / curv if curv > 0 else 1.0 / fps
    # periodicity: other local maxima (height) within 25 % of the range of the best, > 0.3 s away
    rng = float(np.ptp(v))
    inner = np.flatnonzero((v[1:-1] <= v[:-2]) & (v[1:-1] <= v[2:])) + 1
    similar = inner[(v[inner] <= v[i] + 0.25 * rng) & (np.abs(t[inner] - t[i]) > 0.3)]
    return tp, sigma_t, int(similar.size)


def _estimate_peak(
    pair: _Pair, assignments: list[tuple[np.ndarray, list]], marker: str, cutoff_hz: float
) -> dict:
    ctx = pair.ctx
    t_r, v_r = _marker_v(pair.ref_df, marker)
    noise_r = _noise_px(pair.ref_df, marker, cutoff_hz, ctx.fps_ref)
    tp_r, s_r, sim_r = _peak_time(t_r, v_r, ctx.fps_ref, cutoff_hz, noise_r)
    index = {m: i for i, m in enumerate(pair.markers)}
    per = []
    for perm, used in assignments:
        cam_marker = pair.markers[perm[index[marker]]] if marker in index else marker
        t_c, v_c = _marker_v(pair.cam_df, cam_marker)
        noise_c = _noise_px(pair.cam_df, cam_marker, cutoff_hz, pair.fps_cam)
        tp_c, s_c, sim_c = _peak_time(t_c, v_c, pair.fps_cam, cutoff_hz, noise_c)
        per.append((tp_r - tp_c, math.hypot(s_r, s_c), used, cam_marker, tp_c, sim_c))
    i, swap_res = _decide_swap(pair, assignments, [p[0] for p in per])
    lag, sigma, used, cam_marker, tp_c, sim_c = per[i]
    notes = []
    if sim_r or sim_c:
        notes.append(
            f"periodic motion: marker {marker!r} has {sim_r} (reference) and {sim_c} ({pair.cam!r}) other "
            "maxima within 25 % of the highest; the peak method may pair different maxima"
        )
    if abs(lag) > ctx.search_s:
        notes.append(f"peak offset {lag:+.4f} s is outside the search range +-{ctx.search_s:g} s")
    return {
        "offset_s": lag,
        "sigma_s": sigma,
        "swapped": used,
        "residual_px": _geometric_residual(pair, assignments[i][0], lag) if pair.L2 is not None else None,
        "peak_marker": marker,
        "peak_time_ref_s": tp_r,
        "peak_time_cam_s": tp_c,
        "swap_residual_px": swap_res,
        "uncertainty_method": "noise-only propagation sigma_v' / |v''| at both peaks; ignores view bias",
        "warnings": notes,
    }
