"""Frame-to-frame tracking of a fixed set of marker "slots" and their labelling by body or rod geometry.

The tracker is fed one frame at a time (streaming) and keeps, per slot, the last position, a velocity and the
frame it was last seen. Positions are predicted with constant velocity, matched to the detected blobs with
``scipy.optimize.linear_sum_assignment`` on squared distances (gated), then slots of a rigid group (the foot)
that missed their gate are retried with the group's common displacement as prediction. Slot identities are
only *tracking* identities; marker names are given afterwards by :func:`label_slots` from geometry (a Viterbi
pass over the per-frame permutations of each group with a switching penalty, so that labels are consistent
over time and change only when the geometry clearly says so).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from kinesync.digitise_blobs import Blobs

__all__ = [
    "GAIT_MARKERS",
    "WITHHELD",
    "SlotTracker",
    "ambiguous_labels",
    "label_group",
    "label_slots",
    "select_initial",
    "viterbi_path",
    "walking_direction",
]

GAIT_MARKERS = ("shoulder", "hip", "knee", "ankle", "heel", "toe")
WITHHELD = -2  # match value of a slot whose marker was seen merged with another one (reported missing)
_BIG = 1e12


@dataclass
class SlotTracker:
    """Constant-velocity multi-slot tracker with gated optimal assignment.

    Parameters
    ----------
    n_slots : int
        Number of markers tracked.
    groups : list of lists of int
        Rigid groups of slots (for the group-displacement retry); may be empty.
    gate_px : float
        Largest accepted distance between prediction and blob one frame after a sighting.
    gate_growth_px : float
        Added to the gate per extra frame since the slot was last seen.
    max_gate_px : float
        Upper limit of the gate.
    max_coast_frames : int
        After this many frames without a sighting the velocity is no longer extrapolated.
    merge_area_factor : float
        A blob matched to one slot is treated as two merged markers (and dropped for both) when another slot
        that found nothing has it within its gate (or it is elongated) and its area exceeds
        ``merge_area_factor`` times the slot's typical area, unless its flux is no more than
        ``merge_flux_factor`` times the slot's typical flux.
    merge_flux_factor : float
        Two merged markers hold about twice the light of one; a marker smeared by motion blur holds the same,
        its peak lower and its area larger. A blob large by area is still the slot's one marker when its flux
        is at most ``merge_flux_factor`` times the slot's typical flux (1.4, about the geometric mean of one
        and two markers' flux) and blur explains its shape: area x roundness at most the typical area, and
        area at most the blur allowance (:meth:`_blur_allowance`) times it. Measured on 14 rendered studies
        (320x240 to 640x480, 1/50 s and 1/250 s), 877 blobs were over 1.6 times their slot's typical area
        (273 of them merged pairs); 59 had such a shape, and of these the single markers had 0.79-1.28 times
        the typical flux (40 of 42; two up to 2.4), the 17 merged pairs 1.52-2.35.
    min_peak_ratio : float
        A blob whose peak is below this fraction of the slot's typical peak is not that marker (a noise speck
        or a faint reflection near a lost marker's prediction); motion blur may have lowered the peak by
        its blur allowance (:meth:`_blur_allowance`).
    pair_px : float
        Two live slots whose predictions are closer than this (px) are a close pair: when only one of them
        gets a blob and that blob is within ``pair_px`` of the other's prediction too (or nearer to it than
        twice its distance to its own), the blob is either both markers merged (its centroid lies between
        them) or one of them with no way to tell which, so both are reported missing in that frame (a gap,
        never a wrong position). A pair found as two blobs (touching markers split) is kept.
    """

    n_slots: int
    groups: list[list[int]] = field(default_factory=list)
    gate_px: float = 8.0
    gate_growth_px: float = 3.0
    max_gate_px: float = 30.0
    max_coast_frames: int = 5
    merge_area_factor: float = 1.6
    merge_flux_factor: float = 1.4
    min_peak_ratio: float = 0.5
    pair_px: float = 6.0

    def __post_init__(self) -> None:
        self.pos = np.full((self.n_slots, 2), np.nan)
        self.vel = np.zeros((self.n_slots, 2))
        self.last = np.full(self.n_slots, -1, dtype=np.int64)
        self.area = np.full(self.n_slots, np.nan)
        self.peak = np.full(self.n_slots, np.nan)
        self.flux = np.full(self.n_slots, np.nan)
        self.vel_known = np.zeros(self.n_slots, bool)
        # rel[i, j]: position of slot i minus slot j at the last frame both were seen (same group only).
        self._rel = np.full((self.n_slots, self.n_slots, 2), np.nan)
        self._rel_is_pos = False  # rel of every same-group pair is still to be taken from pos (see rel)
        self.same_group = np.zeros((self.n_slots, self.n_slots), bool)
        for grp in self.groups:
            self.same_group[np.ix_(grp, grp)] = True
        np.fill_diagonal(self.same_group, False)
        self._pair_i, self._pair_j = np.nonzero(self.same_group)  # same-group pairs (i != j)
        # The last frame in which every slot was found with a known velocity by the fast path of update
        # (-1: none or not since): then every ``last`` is that frame and every ``vel_known`` True, which the
        # tracking loop and predict use without looking at the arrays.
        self.steady_at = -1

    @property
    def rel(self) -> np.ndarray:
        """(n_slots, n_slots, 2) px: slot i's position minus slot j's at the last frame both were seen (same
        group only, else NaN). After a frame in which every slot was found it is taken from ``pos`` only when
        read (the common frame leaves it pending: it is needed only once a group member goes missing)."""
        if self._rel_is_pos:
            self._rel[self._pair_i, self._pair_j] = self.pos[self._pair_i] - self.pos[self._pair_j]
            self._rel_is_pos = False
        return self._rel

    @rel.setter
    def rel(self, value: np.ndarray) -> None:
        self._rel = value
        self._rel_is_pos = False

    def _update_rel(self, found: np.ndarray) -> None:
        pair = self.same_group & found[:, None] & found[None, :]
        if pair.any():
            diff = self.pos[:, None, :] - self.pos[None, :, :]
            self.rel[pair] = diff[pair]

    @property
    def initialised(self) -> bool:
        return bool((self.last >= 0).any())

    def start(
        self,
        frame: int,
        uv_px: np.ndarray,
        area_px: np.ndarray,
        peak: np.ndarray,
        flux: np.ndarray | None = None,
    ) -> None:
        """Start tracking at ``frame`` with slot positions ``uv_px`` (n_slots, 2) px (NaN rows = unseen),
        their blobs' areas, peaks and fluxes (n_slots,) (``Blobs``; flux None: unknown)."""
        ok = np.isfinite(uv_px).all(axis=1)
        self.pos = np.where(ok[:, None], uv_px, np.nan)
        self.vel = np.zeros((self.n_slots, 2))
        self.last = np.where(ok, frame, -1)
        self.area = np.where(ok, area_px, np.nan)
        self.peak = np.where(ok, peak, np.nan)
        self.flux = np.where(ok, flux, np.nan) if flux is not None else np.full(self.n_slots, np.nan)
        self.vel_known = np.zeros(self.n_slots, bool)
        self.rel = np.full((self.n_slots, self.n_slots, 2), np.nan)
        self._update_rel(ok)
        self.steady_at = -1

    def reacquire(
        self,
        frame: int,
        uv_px: np.ndarray,
        area_px: np.ndarray,
        peak: np.ndarray,
        sets: list[list[int]],
        flux: np.ndarray | None = None,
    ) -> np.ndarray | None:
        """Re-identify every slot from a complete, freshly selected marker set (see :func:`select_initial`).

        ``uv_px`` (n_slots, 2) holds the new positions in the slot layout of :func:`select_initial` (gait:
        upper three, then the foot group); within each list of ``sets`` the new positions are matched to the
        slots' predictions after removing the set's mean displacement (Hungarian), so identities are kept
        even when the whole set moved further than a gate (e.g. the frame after the start, when no velocity
        is known yet, or after a marker was lost). Returns the index into ``uv_px`` per slot, or None (and
        changes nothing) when the new set contradicts a slot tracked with known velocity up to the previous
        frame (its new position outside its gate), puts a slot further than ``max_gate_px`` from its
        prediction, or is much fainter than a slot's typical peak: the selection then picked a distractor.
        """
        pred, gate = self.predict(frame)
        match = np.arange(self.n_slots)
        for grp in sets:
            g = np.asarray(grp)
            p = pred[g]
            if not np.isfinite(p).all():
                continue
            a = p - p.mean(axis=0)
            b = uv_px[g] - uv_px[g].mean(axis=0)
            rows, cols = linear_sum_assignment(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2))
            match[g[rows]] = g[cols]
        new = uv_px[match]
        gap = np.where(self.last >= 0, frame - self.last, 0)
        sure = (gap == 1) & self.vel_known
        dist = np.hypot(*(new - pred).T)
        # Slots lost for longer than the coasting limit have no usable prediction (their markers may be
        # anywhere by now): only slots seen within it must lie within max_gate_px of the new set.
        seen = (self.last >= 0) & (gap <= self.max_coast_frames)
        if (dist[sure] > gate[sure]).any() or (dist[seen] > self.max_gate_px).any():
            return None
        if (np.asarray(peak)[match] < self.min_peak_ratio * self.peak).any():
            return None
        recent = (gap >= 1) & (gap <= self.max_coast_frames)
        self.vel = np.where(
            recent[:, None],
            (new - np.where(recent[:, None], self.pos, 0.0)) / np.maximum(gap, 1)[:, None],
            0.0,
        )
        self.vel_known = recent.copy()
        self.pos = new.copy()
        self.last = np.full(self.n_slots, frame, dtype=np.int64)
        self.area = np.asarray(area_px, dtype=np.float64)[match]
        self.peak = np.asarray(peak, dtype=np.float64)[match]
        self.flux = (
            np.asarray(flux, dtype=np.float64)[match] if flux is not None else np.full(self.n_slots, np.nan)
        )
        self._update_rel(np.ones(self.n_slots, bool))
        self.steady_at = -1
        return match

    def predict(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Predicted positions (n_slots, 2) px and gates (n_slots,) px for ``frame`` (NaN: never seen)."""
        if self.steady_at == frame - 1 or (self.last == frame - 1).all():  # every marker seen last frame
            return self.pos + self.vel, np.full(self.n_slots, self.gate_px)
        gap = np.where(self.last >= 0, frame - self.last, 0)
        coast = np.minimum(gap, self.max_coast_frames)[:, None]
        pred = self.pos + self.vel * coast
        # Markers missing for longer than the coasting limit move on with the median velocity of the markers
        # tracked up to the previous frame (the body or the rod as a whole).
        fresh_v = (gap == 1) & self.vel_known
        long_gone = gap > self.max_coast_frames
        if long_gone.any() and fresh_v.any():
            v_all = np.median(self.vel[fresh_v], axis=0)
            pred[long_gone] += v_all * (gap[long_gone] - self.max_coast_frames)[:, None]
        gate = np.minimum(self.gate_px + self.gate_growth_px * np.maximum(gap - 1, 0), self.max_gate_px)
        if self.groups:
            # A group member not seen in the previous frame follows the members that were, keeping its offset.
            fresh = gap == 1
            stale = (gap > 1) | (self.last < 0)
            use = self.same_group & stale[:, None] & fresh[None, :] & np.isfinite(self.rel[..., 0])
            rows = use.any(axis=1)
            if rows.any():
                cand = np.where(use[rows][..., None], pred[None, :, :] + self.rel[rows], np.nan)
                pred[rows] = np.nanmean(cand, axis=1)
                gate[rows] = self.gate_px + self.gate_growth_px
        return pred, gate

    def register_groups(
        self, frame: int, blobs: Blobs, pred: np.ndarray, gate: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Predictions of the rigid groups none of whose members has a velocity yet (the frame after the
        start, also of the backward tracker, when the group was not seen then), shifted by the displacement
        that best lays the group onto ``blobs``.

        Such a group is predicted where it was, and a foot moving several px per frame with its markers a
        few px apart then gives one marker's blob to its neighbour (a toe slot on the ankle's blob for 15
        frames of a rendered 320x240 walk, 10 px off). The candidate displacements are those that put one
        live member on a blob within ``max_gate_px``, and none; each scores the members' squared distances
        to their nearest blobs (a merged blob may serve two), capped at their gates; the lowest wins when it
        beats no displacement. Returns ``pred`` (n_slots, 2) px, changed only in such groups, and ``gate``
        (n_slots,) px unchanged; both are ``predict``'s otherwise (the steady frame returns at once).

        A group lost for a while after it had moved is left to ``predict`` (its members' last velocities
        and offsets): laid onto a frontal camera's foot, where ankle and heel stay merged 3-4 px from the
        toe, the toe's blob was then held back as a close pair's (``pair_px``) in every frame, and a
        3-camera walk lost 32-39 rows per walk (toe rows the coasting predictions found).
        """
        if not self.groups or len(blobs) == 0 or self.steady_at == frame - 1:
            return pred, gate
        uv = blobs.uv_px
        out = pred
        for grp in self.groups:
            g = np.asarray(grp)
            g = g[np.isfinite(pred[g]).all(axis=1)]
            if g.size < 2 or self.vel_known[g].any():
                continue
            p = pred[g]  # (G, 2)
            d = uv[None, :, :] - p[:, None, :]  # (G, N, 2)
            near = (d**2).sum(axis=2) <= self.max_gate_px**2
            shifts = np.vstack([np.zeros((1, 2)), d[near]])  # (S, 2)
            q = p[None, :, None, :] + shifts[:, None, None, :] - uv[None, None, :, :]  # (S, G, N, 2)
            nearest = (q**2).sum(axis=3).min(axis=2)  # (S, G)
            score = np.minimum(nearest, gate[g][None, :] ** 2).sum(axis=1)  # (S,)
            best = int(np.argmin(score))
            if best > 0 and score[best] < score[0]:
                out = out.copy() if out is pred else out
                out[g] = p + shifts[best]
        return out, gate

    def update(
        self, frame: int, blobs: Blobs, *, pred: np.ndarray | None = None, gate: np.ndarray | None = None
    ) -> np.ndarray:
        """Match the slots to ``blobs`` of ``frame``; return the blob index per slot (-1 = not found,
        ``WITHHELD`` = -2: seen merged with a close slot's marker, see ``pair_px``).

        ``pred`` and ``gate`` may be passed when already computed by :meth:`predict` and
        :meth:`register_groups` for this frame (else both are applied here).

        The common case, every slot's nearest acceptable blob within its gate is unique and no two slots share
        it, takes a fast path (:meth:`_update_unique`) with the same result as the general one (Hungarian
        assignment, rigid-group retry, merged-blob check: :meth:`_match_general`, :meth:`_commit`).
        """
        if pred is None or gate is None:
            pred, gate = self.register_groups(frame, blobs, *self.predict(frame))
        if len(blobs) == 0:
            return np.full(self.n_slots, -1, dtype=np.int64)
        match = self._update_unique(frame, blobs, pred, gate)
        if match is None:
            match = self._match_general(blobs, pred, gate)
            self._commit(frame, blobs, match)
        return match

    def _update_unique(
        self, frame: int, blobs: Blobs, pred: np.ndarray, gate: np.ndarray
    ) -> np.ndarray | None:
        """Fast path of :meth:`update`; None (and nothing changed) when it does not apply.

        It applies when every slot has an acceptable blob (within its gate, bright enough), its nearest
        acceptable blob is strictly nearer than any other, and these nearest blobs are all different. Taking
        each slot's nearest blob then costs the sum of the row minima of the gated cost matrix, a lower bound
        that every other assignment exceeds: it is the unique Hungarian optimum. Every slot is matched, so
        there is no group retry, and no slot is left without a blob, so the merge check drops only large,
        elongated blobs. Plain Python on the few slots and blobs (numpy's per-call overhead dominates at this
        size), with the same IEEE arithmetic as the general path; when every slot is found the state is
        updated here too, else by :meth:`_commit`.
        """
        n_b = len(blobs)
        if n_b < self.n_slots:
            return None
        bu = blobs.u_px.tolist()
        bv = blobs.v_px.tolist()
        bp = blobs.peak.tolist()
        g2 = (gate**2).tolist()
        low = (self.min_peak_ratio * self.peak).tolist()  # NaN (typical peak unknown): any blob is bright
        br = blobs.roundness.tolist()
        blur: list[float] = []  # the blur allowances, computed once a raw peak fails (their gain is >= 1)
        taken = [False] * n_b
        pick = []
        for i, (pu, pv) in enumerate(pred.tolist()):
            gi, li = g2[i], low[i]
            best = -1
            d_best = d_next = math.inf
            for j in range(n_b):
                du = pu - bu[j]
                d = du * du
                if d > gi:  # outside the gate already in u (d only grows: skip the rest)
                    continue
                dv = pv - bv[j]
                d = d + dv * dv
                if d > gi:
                    continue
                if bp[j] < li:  # too faint, unless motion blur lowered the peak
                    if not blur:
                        blur = self._blur_allowance().tolist()
                    bi, r = blur[i], br[j]
                    if bp[j] * (bi if r <= 0.0 or bi < 1.0 / r else 1.0 / r) < li:
                        continue
                if d < d_best:
                    best, d_best, d_next = j, d, d_best
                elif d < d_next:
                    d_next = d
            if best < 0 or not d_best < d_next or taken[best]:
                return None
            taken[best] = True
            pick.append(best)
        area = self.area.tolist()
        ba = blobs.area_px.tolist()
        f = self.merge_area_factor
        dropped = [ba[j] > f * a and br[j] < 0.55 for j, a in zip(pick, area, strict=True)]
        if any(dropped) and blobs.flux is not None:  # large by area, not by flux, as blur allows: one marker
            blur = blur or self._blur_allowance().tolist()
            ff = self.merge_flux_factor
            bf = blobs.flux.tolist()
            typ = self.flux.tolist()
            dropped = [
                x and not (bf[j] <= ff * t and ba[j] * br[j] <= a and ba[j] <= bl * a)
                for x, j, t, a, bl in zip(dropped, pick, typ, area, blur, strict=True)
            ]
        match = np.asarray(pick, dtype=np.int64)
        if any(dropped):
            match[np.asarray(dropped)] = -1
            self._commit(frame, blobs, match)
            return match
        # Every slot found: the state update of _commit, slot by slot, into one (n_slots, 8) table.
        pos = self.pos.tolist()
        last = self.last.tolist()
        peak = self.peak.tolist()
        flux = self.flux.tolist()
        bf = blobs.flux.tolist() if blobs.flux is not None else [math.nan] * n_b
        coast = self.max_coast_frames
        isfinite = math.isfinite
        rows = []
        for i, j in enumerate(pick):
            gap = max(frame - last[i], 1)
            nu, nv = bu[j], bv[j]
            vu = (nu - pos[i][0]) / gap
            vv = (nv - pos[i][1]) / gap
            ok = last[i] >= 0 and isfinite(vu) and isfinite(vv) and gap <= coast
            a_old, p_old, f_old = area[i], peak[i], flux[i]
            rows.append(
                (
                    nu,
                    nv,
                    vu if ok else 0.0,
                    vv if ok else 0.0,
                    0.8 * a_old + 0.2 * ba[j] if isfinite(a_old) else ba[j],
                    0.8 * p_old + 0.2 * bp[j] if isfinite(p_old) else bp[j],
                    1.0 if ok else 0.0,
                    0.8 * f_old + 0.2 * bf[j] if isfinite(f_old) else bf[j],
                )
            )
        table = np.array(rows, dtype=np.float64)
        self.pos = table[:, 0:2]
        self.vel = table[:, 2:4]
        self.area = table[:, 4]
        self.peak = table[:, 5]
        self.vel_known = table[:, 6] > 0.0
        self.flux = table[:, 7]
        self.last[:] = frame
        if all(r[6] > 0.0 for r in rows):
            self.steady_at = frame
        self._rel_is_pos = bool(self._pair_i.size)  # rel = these positions' differences, taken when read
        return match

    def _blur_allowance(self) -> np.ndarray:
        """(n_slots,) Largest factor by which motion blur can have lowered a slot's peak: ``1 + speed / d``.

        A marker of diameter d (from the slot's typical area) smeared over its path in one frame interval
        (``speed`` px per frame, the longest exposure possible) spreads its light over ``d + speed`` px
        instead of d. 1 where the velocity or size is unknown. A blob's own elongation says how much of
        this it used: its peak is compared times ``min(allowance, 1 / roundness)``, so a round speck next to
        a moving marker gets no more than its roundness allows and a blur streak no more than its slot's
        speed explains.
        """
        speed = np.hypot(self.vel[:, 0], self.vel[:, 1])
        diameter = 2.0 * np.sqrt(self.area / np.pi)
        with np.errstate(invalid="ignore", divide="ignore"):
            allow = 1.0 + speed / diameter
        return np.where(self.vel_known & np.isfinite(allow), allow, 1.0)

    def _gated_d2(
        self, blobs: Blobs, pred: np.ndarray, gate: np.ndarray, allow: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Squared distances (n_slots, N) px^2, ``_BIG`` outside a slot's gate or for too faint a blob, and
        the blobs' peak acceptability (n_slots, N) bool; ``allow`` (n_slots,): :meth:`_blur_allowance`."""
        uv = blobs.uv_px
        live = np.isfinite(pred).all(axis=1)
        d2 = ((pred[:, None, :] - uv[None, :, :]) ** 2).sum(axis=2)
        with np.errstate(divide="ignore"):
            gain = np.minimum(allow[:, None], 1.0 / blobs.roundness[None, :])
        bright = ~(blobs.peak[None, :] * gain < self.min_peak_ratio * self.peak[:, None])  # NaN typical: any
        return np.where(live[:, None] & bright & (d2 <= (gate**2)[:, None]), d2, _BIG), bright

    def _match_general(self, blobs: Blobs, pred: np.ndarray, gate: np.ndarray) -> np.ndarray:
        """Hungarian assignment on gated squared distances, rigid-group retry and merged-blob check."""
        match = np.full(self.n_slots, -1, dtype=np.int64)
        uv = blobs.uv_px
        live = np.isfinite(pred).all(axis=1)
        allow = self._blur_allowance()
        d2, bright = self._gated_d2(blobs, pred, gate, allow)
        rows, cols = linear_sum_assignment(d2)
        good = d2[rows, cols] < _BIG
        match[rows[good]] = cols[good]
        # Rigid-group retry: an unmatched slot moves with the matched members of its group.
        for grp in self.groups if (match < 0).any() else ():
            g = np.asarray(grp)
            seen = g[(match[g] >= 0) & live[g]]
            miss = g[(match[g] < 0) & live[g]]
            if seen.size == 0 or miss.size == 0:
                continue
            shift = (uv[match[seen]] - self.pos[seen]).mean(axis=0)
            pred2 = self.pos[miss] + shift
            free = np.setdiff1d(np.arange(len(blobs)), match[match >= 0])
            if free.size == 0:
                continue
            d2b = ((pred2[:, None, :] - uv[free][None, :, :]) ** 2).sum(axis=2)
            d2b = np.where((d2b <= (self.gate_px**2)) & bright[np.ix_(miss, free)], d2b, _BIG)
            r2, c2 = linear_sum_assignment(d2b)
            ok2 = d2b[r2, c2] < _BIG
            match[miss[r2[ok2]]] = free[c2[ok2]]
        # Merged blobs (two markers so close that they form one component): a blob much larger than the
        # slot's usual one, and not just one marker smeared by motion blur (its flux no larger than one
        # marker's), is dropped when it is elongated, or when another live slot that found nothing has it
        # within its gate.
        taken = np.flatnonzero(match >= 0)
        if taken.size:
            b = match[taken]
            big = blobs.area_px[b] > self.merge_area_factor * self.area[taken]
            if blobs.flux is not None:
                a_b, a_typ = blobs.area_px[b], self.area[taken]
                big &= ~(
                    (blobs.flux[b] <= self.merge_flux_factor * self.flux[taken])
                    & (a_b * blobs.roundness[b] <= a_typ)
                    & (a_b <= allow[taken] * a_typ)
                )
            if big.any():
                lone = live & (match < 0)
                claimed = (d2[np.ix_(lone, b)] < _BIG).any(axis=0) if lone.any() else np.zeros(b.size, bool)
                match[taken[big & (claimed | (blobs.roundness[b] < 0.55))]] = -1
                # A blob too big for the slot that took it may be the own, larger marker of a lone slot whose
                # prediction ran further off (a decelerating foot): it goes to that slot if it is not too big
                # for it either (else it stays dropped: two markers merged).
                freed = b[big & claimed]
                lone_i = np.flatnonzero(lone)
                if freed.size:
                    limit = self.merge_area_factor * self.area[lone_i][:, None]  # NaN: unknown, fits
                    fits = ~(blobs.area_px[freed][None, :] > limit)
                    d2f = np.where(fits, d2[np.ix_(lone_i, freed)], _BIG)
                    r3, c3 = linear_sum_assignment(d2f)
                    ok3 = d2f[r3, c3] < _BIG
                    match[lone_i[r3[ok3]]] = freed[c3[ok3]]
        if (match < 0).any() and (match >= 0).any():
            self._drop_ambiguous(match, uv, pred, live)
        return match

    def _drop_ambiguous(self, match: np.ndarray, uv: np.ndarray, pred: np.ndarray, live: np.ndarray) -> None:
        """Close pairs with one blob: both slots get ``WITHHELD`` (missing; see ``pair_px``), in place."""
        found = match >= 0
        d_pred = np.hypot(*(pred[:, None, :] - pred[None, :, :]).transpose(2, 0, 1))  # (M, M) px
        with np.errstate(invalid="ignore"):
            close = (d_pred < self.pair_px) & live[:, None] & live[None, :]
        np.fill_diagonal(close, False)
        lone = found[:, None] & ~found[None, :] & close  # i found, j (close to i) not
        if not lone.any():
            return
        i_idx, j_idx = np.nonzero(lone)
        b_uv = uv[match[i_idx]]
        d_own = np.hypot(*(b_uv - pred[i_idx]).T)
        d_other = np.hypot(*(b_uv - pred[j_idx]).T)
        amb = d_other < np.maximum(self.pair_px, 2.0 * d_own)
        match[i_idx[amb]] = WITHHELD
        match[j_idx[amb]] = WITHHELD

    def record(self, frame: int, blobs: Blobs, match: np.ndarray) -> None:
        """Record slots found in ``frame`` after :meth:`update` (``match[i] >= 0``: slot i is blob
        ``match[i]``; others unchanged), e.g. two merged markers told apart (:mod:`kinesync.deblend`)."""
        self._commit(frame, blobs, match)

    def _commit(self, frame: int, blobs: Blobs, match: np.ndarray) -> None:
        """Update positions, velocities, typical area and peak of the slots found in ``frame``."""
        found = match >= 0
        if not found.any():
            return
        _ = self.rel  # a pending rel is taken from the positions before they change
        uv = blobs.uv_px
        new = uv[match[found]]
        gap = np.maximum(frame - self.last[found], 1)[:, None]
        prev_ok = self.last[found] >= 0
        v_new = (new - self.pos[found]) / gap
        v_ok = prev_ok & np.isfinite(v_new).all(axis=1) & (gap[:, 0] <= self.max_coast_frames)
        self.vel[found] = np.where(v_ok[:, None], v_new, 0.0)
        self.vel_known[found] = v_ok
        self.pos[found] = new
        self.last[found] = frame
        b = match[found]
        self.area[found] = _smoothed(self.area[found], blobs.area_px[b])
        self.peak[found] = _smoothed(self.peak[found], blobs.peak[b])
        if blobs.flux is not None:
            self.flux[found] = _smoothed(self.flux[found], blobs.flux[b])
        self._update_rel(found)


def _smoothed(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """A slot's typical value after a sighting: ``0.8 old + 0.2 new`` (``new`` where ``old`` is unknown)."""
    return np.where(np.isfinite(old), 0.8 * old + 0.2 * new, new)


def _gait_combo_cost(uv: np.ndarray, quality: np.ndarray, combos: np.ndarray) -> np.ndarray:
    """Plausibility cost of each 6-blob combination as a right-side gait marker set (lower = better)."""
    p = uv[combos]  # (K, 6, 2)
    order = np.argsort(p[:, :, 1], axis=1)
    p = np.take_along_axis(p, order[:, :, None], axis=1)
    upper, foot = p[:, :3], p[:, 3:]
    foot_c = foot.mean(axis=1)
    height = np.maximum(foot_c[:, 1] - upper[:, 0, 1], 1.0)
    spread = np.sqrt(((foot[:, :, None, :] - foot[:, None, :, :]) ** 2).sum(axis=3)).max(axis=(1, 2))
    chain_u = np.concatenate([upper[:, :, 0], foot_c[:, None, 0]], axis=1)
    horiz = chain_u.std(axis=1)
    chain_v = np.concatenate([upper[:, :, 1], foot_c[:, None, 1]], axis=1)
    gaps = np.diff(chain_v, axis=1) / height[:, None]
    gap_pen = np.clip(0.12 - gaps, 0.0, None).sum(axis=1) * 10.0
    foot_gap = (foot[:, :, 1].min(axis=1) - upper[:, 2, 1]) / np.maximum(spread, 1.0)
    q = quality[combos].mean(axis=1)
    return (
        3.0 * spread / height
        + horiz / height
        + gap_pen
        + np.clip(1.0 - foot_gap, 0.0, None)
        + np.where(height < 20.0, 5.0, 0.0)
        - 0.5 * q
    )


def select_initial(blobs: Blobs, *, kind: str, n_markers: int, max_candidates: int = 12) -> np.ndarray | None:
    """Pick the blobs that start the tracks; return their indices into ``blobs`` or None.

    For ``kind="gait"`` (six markers) the six blobs forming the most plausible body chain (three upper markers
    roughly above a compact foot group of three; see :func:`_gait_combo_cost`) among the ``max_candidates``
    best-quality blobs; the first three indices are the upper markers from top to bottom, the last three the
    foot group in no particular order. For other kinds the ``n_markers`` best-quality blobs.
    """
    n = len(blobs)
    if n < n_markers:
        return None
    cand = np.argsort(-blobs.quality, kind="stable")[:max_candidates]
    if kind != "gait":
        return cand[:n_markers]
    uv = blobs.uv_px
    combos = cand[np.array(list(itertools.combinations(range(cand.size), n_markers)), dtype=np.intp)]
    cost = _gait_combo_cost(uv, blobs.quality, combos)
    best = combos[int(np.argmin(cost))]
    return best[np.argsort(uv[best, 1], kind="stable")]


def walking_direction(tracks_uv: np.ndarray) -> float:
    """+1 if the subject walks towards +u (left to right in the image), else -1.

    Parameters
    ----------
    tracks_uv : ndarray, shape (T, M, 2)
        Slot positions in px (NaN = missing).
    """
    du = np.diff(tracks_uv[:, :, 0], axis=0)
    du = du[np.isfinite(du)]
    if du.size == 0:
        return 1.0
    # Median over all markers and frames: robust to the foot's stance (zero) phases.
    med = float(np.median(du))
    if med == 0.0:
        med = float(np.mean(du))
    return 1.0 if med >= 0.0 else -1.0


def _hinge(x: np.ndarray) -> np.ndarray:
    """max(x, 0) with NaN (a missing marker) counting as 0."""
    return np.where(np.isfinite(x), np.clip(x, 0.0, None), 0.0)


def _order_cost(s: np.ndarray, margin: float) -> np.ndarray:
    """Order-violation cost of projections ``s`` (..., k) that should increase along the last axis.

    Sum over consecutive pairs of ``hinge(s_i - s_(i+1) + margin)`` plus the first vs the last pair (so that a
    missing middle marker still constrains the ends). Missing values (NaN) contribute nothing.
    """
    return _hinge(s[..., :-1] - s[..., 1:] + margin).sum(axis=-1) + _hinge(s[..., 0] - s[..., -1] + margin)


def _foot_cost(foot_uv: np.ndarray, direction: float, margin: float) -> np.ndarray:
    """Geometric cost of (heel, ankle, toe) candidates, foot_uv shape (..., 3, 2) px in that label order.

    Heel = back end and toe = front end along the walking direction (the ankle between them); the ankle lies
    above the heel-toe line (the malleolus is several cm above it, whatever the foot's pitch), which decides
    when heel and ankle are level along the walking direction (foot flat, ankle over the heel).
    """
    s = foot_uv[..., 0] * direction  # (..., 3): heel, ankle, toe projections on the walking direction
    order = _order_cost(s, margin)
    heel, ankle, toe = foot_uv[..., 0, :], foot_uv[..., 1, :], foot_uv[..., 2, :]
    axis = toe - heel
    rel = ankle - heel
    length = np.hypot(axis[..., 0], axis[..., 1])
    # Height of the ankle above the heel->toe line, px (image v points down; walking direction sets the side).
    cross = axis[..., 0] * rel[..., 1] - axis[..., 1] * rel[..., 0]
    height = -direction * cross / np.where(length > 0, length, np.nan)
    return order + _hinge(margin - height)


def viterbi_path(cost: np.ndarray, switch_cost: float) -> np.ndarray:
    """Minimum-cost state path: cost (T, S) per frame and state, uniform ``switch_cost`` between different
    states -> (T,) state per frame (ties: the lowest state index)."""
    return _viterbi_many(cost[None], switch_cost)[0]


def _viterbi_many(cost: np.ndarray, switch_cost: float | np.ndarray) -> np.ndarray:
    """:func:`viterbi_path` of G independent chains at once: cost (G, T, S) -> paths (G, T) (fewer numpy calls
    per frame). ``switch_cost``: uniform between different states, or (G, T, S, S) the cost of going from
    state a in frame t-1 to state b in frame t at ``[g, t, a, b]`` (t = 0 unused). Ties go to the lowest
    state index, as ``np.argmin``."""
    n_g, n_t, n_s = cost.shape
    back = np.zeros((n_t, n_g, n_s), dtype=np.intp)
    acc = cost[:, 0].copy()
    if np.ndim(switch_cost) == 0:
        trans = np.broadcast_to(float(switch_cost) * (1.0 - np.eye(n_s)), (n_t, n_g, n_s, n_s))
    else:
        trans = np.ascontiguousarray(np.asarray(switch_cost, dtype=float).transpose(1, 0, 2, 3))  # (T,G,S,S)
    cost_t = np.ascontiguousarray(cost.transpose(1, 0, 2))  # (T, G, S)
    for t in range(1, n_t):
        tot = acc[:, :, None] + trans[t]  # (group, from, to)
        back[t] = np.argmin(tot, axis=1)
        acc = tot.min(axis=1) + cost_t[t]  # the minimum is tot at the argmin, exactly
    path = np.empty((n_g, n_t), dtype=np.intp)
    last = np.argmin(acc, axis=1)
    back_l = back.tolist()
    for g in range(n_g):
        state = int(last[g])
        row = [0] * n_t
        row[n_t - 1] = state
        for t in range(n_t - 1, 0, -1):
            state = back_l[t][g][state]
            row[t - 1] = state
        path[g] = row
    return path


def _switch_costs(group_uv: np.ndarray, perms: np.ndarray, switch_cost: float) -> np.ndarray:
    """Cost of changing a group's slot-to-label permutation between consecutive frames, (T, P, P).

    ``switch_cost`` times (1 + the number of slots that change label although they were found in both
    frames): a slot the tracker followed from one frame to the next is most likely the same marker, so
    relabelling it needs more geometric evidence than relabelling slots that were just lost or found again.
    Where the geometry cannot tell two labellings apart (a marker of the group missing for a while), the
    label change then falls where the tracker lost its slots, not anywhere in between.

    Parameters
    ----------
    group_uv : ndarray, shape (T, k, 2)
        The group's slot positions in px (NaN = missing).
    perms : ndarray of int, shape (P, k)
        The candidate permutations (label -> slot).
    switch_cost : float
        Cost of a label change between frames where the changed slots were not both found.
    """
    found = np.isfinite(group_uv).all(axis=2)  # (T, k)
    both = np.zeros_like(found)
    both[1:] = found[1:] & found[:-1]  # slot followed from frame t-1 to frame t
    inv = np.argsort(perms, axis=1)  # (P, k): slot -> label
    moved = inv[:, None, :] != inv[None, :, :]  # (P, P, k): slots whose label a change a -> b alters
    n_moved = np.einsum("abk,tk->tab", moved.astype(float), both.astype(float))  # (T, P, P)
    return switch_cost * moved.any(axis=2)[None] * (1.0 + n_moved)


def label_group(cost: np.ndarray, *, switch_cost_px: float = 2.0) -> np.ndarray:
    """Temporally consistent permutation per frame from per-frame permutation costs (Viterbi).

    Parameters
    ----------
    cost : ndarray, shape (T, P)
        Geometric cost (px) of each of the P = k! permutations (``itertools.permutations(range(k))`` order).
    switch_cost_px : float
        Penalty (px) for changing the permutation between consecutive frames.

    Returns
    -------
    ndarray of int, shape (T,)
        Index of the chosen permutation per frame.
    """
    return viterbi_path(cost, switch_cost_px)


def label_slots(
    tracks_uv: np.ndarray,
    *,
    kind: str,
    switch_cost_px: float = 2.0,
    margin_px: float = 0.5,
) -> np.ndarray:
    """Name the tracking slots, frame by frame.

    Parameters
    ----------
    tracks_uv : ndarray, shape (T, M, 2)
        Slot positions in px (NaN = missing). For ``kind="gait"`` slots 0..2 are the upper group and 3..5 the
        foot group (as from :func:`select_initial`); for ``kind="rod"`` two slots.
    kind : {"gait", "rod"}
    switch_cost_px : float
        Penalty (px) for changing the slot-to-label permutation between consecutive frames, times (1 + the
        number of relabelled slots that were found in both frames; see ``_switch_costs``).
    margin_px : float
        Geometric relations closer than this (px) count as ties (continuity decides).

    Returns
    -------
    ndarray of int, shape (T, M)
        ``src[t, j]`` = the slot that carries label j in frame t; labels in the order ``GAIT_MARKERS`` (gait)
        or ``(A, B)`` (rod).
    """
    n_t, n_m = tracks_uv.shape[:2]
    if kind == "gait":
        perms = np.array(list(itertools.permutations(range(3))), dtype=np.intp)  # (6, 3): label -> slot
        src = np.empty((n_t, 6), dtype=np.intp)
        upper = tracks_uv[:, :3][:, perms]  # (T, 6, 3, 2)
        direction = walking_direction(tracks_uv)
        foot = tracks_uv[:, 3:][:, perms]  # candidate (heel, ankle, toe)
        # Both groups' Viterbi passes (label_group) at once.
        costs = np.stack([_order_cost(upper[..., 1], margin_px), _foot_cost(foot, direction, margin_px)])
        trans = np.stack(
            [_switch_costs(tracks_uv[:, g], perms, switch_cost_px) for g in (slice(0, 3), slice(3, 6))]
        )
        path_upper, path_foot = _viterbi_many(costs, trans)
        src[:, :3] = perms[path_upper]  # shoulder, hip, knee: increasing v
        hat = 3 + perms[path_foot]
        src[:, 3] = hat[:, 1]  # ankle
        src[:, 4] = hat[:, 0]  # heel
        src[:, 5] = hat[:, 2]  # toe
        return src
    if kind == "rod":
        src = np.broadcast_to(np.arange(n_m, dtype=np.intp), (n_t, n_m)).copy()
        d = tracks_uv[:, 1] - tracks_uv[:, 0]
        both = np.isfinite(d).all(axis=1)
        if not both.any():
            return src
        vertical = np.abs(d[both, 1]) > np.abs(d[both, 0])
        # Slot 0 is A when it is the end with smaller v (vertical rod) / smaller u (horizontal rod).
        slot0_is_a = np.where(vertical, d[both, 1] > 0, d[both, 0] > 0)
        return src if slot0_is_a.mean() >= 0.5 else src[:, ::-1].copy()
    raise ValueError(f"unknown kind {kind!r}")


def ambiguous_labels(
    labelled_uv: np.ndarray,
    *,
    kind: str,
    direction: float,
    pair_px: float,
    min_gain_px: float,
    margin_px: float = 0.5,
) -> np.ndarray:
    """Frames in which two close foot markers cannot be told apart by geometry.

    Parameters
    ----------
    labelled_uv : ndarray, shape (T, M, 2)
        Labelled positions in px (gait: ``GAIT_MARKERS`` order), NaN = missing.
    kind : {"gait", "rod"}
        Only gait has a group that can be ambiguous (the foot); rods give no mask.
    direction : float
        Walking direction in the image (+1 towards +u), see :func:`walking_direction`.
    pair_px : float
        Two foot markers closer than this (px) are a close pair.
    min_gain_px : float
        The labelling of a close pair is trusted only when swapping the two labels raises the foot's
        geometric cost (:func:`_foot_cost`, px) by at least this much.
    margin_px : float
        As in :func:`label_slots`.

    Returns
    -------
    ndarray of bool, shape (T, M)
        True where a label is unreliable (both markers of such a pair): report it missing rather than
        possibly swapped (a swap is an error of the pair's separation).
    """
    n_t, n_m = labelled_uv.shape[:2]
    bad = np.zeros((n_t, n_m), bool)
    if kind != "gait" or n_t == 0:
        return bad
    foot_idx = [GAIT_MARKERS.index(m) for m in ("heel", "ankle", "toe")]
    foot = labelled_uv[:, foot_idx]  # (T, 3, 2)
    base = _foot_cost(foot, direction, margin_px)
    for a, b in ((0, 1), (0, 2), (1, 2)):
        d = np.hypot(*(foot[:, a] - foot[:, b]).T)
        with np.errstate(invalid="ignore"):
            close = d < pair_px  # NaN (one missing): False
        if not close.any():
            continue
        swap = [0, 1, 2]
        swap[a], swap[b] = b, a
        gain = _foot_cost(foot[:, swap], direction, margin_px) - base
        amb = close & ~(gain >= min_gain_px)
        bad[amb, foot_idx[a]] = True
        bad[amb, foot_idx[b]] = True
    return bad
