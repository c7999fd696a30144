"""One object's orientation mixture, a call at a time (DESIGN §5's :class:`OrientationMixture`).

The rules are :class:`~activepose.estimate.orientation.MixtureBank`'s (paper §3.3). The engine keeps what it
learnt between calls: each measurement's closest component, each component's symmetry-expanded rotation, and the
pairs close enough to merge. It updates them only for the components that moved, in compiled kernels (numba,
cached on disk, compiled on first use). A call therefore costs the same whatever the number of components, plus
one pass over the members of the component it refits; a large component takes one Gauss-Newton step instead and
is refitted when its count doubles and before a read (:data:`INCREMENTAL_MIN`). ``_ReferenceMixture``, the
interface on a one-object bank as it used to be, is the reference it is tested against.
"""

from __future__ import annotations

import numpy as np

from activepose.errors import InputError
from activepose.geometry import se3, so3

from .mixture_kernels import _kernels
from .orientation import Component, MixtureBank, mixture_entropy_upper_bound

__all__ = ["OrientationMixture"]


# ---------------------------------------------------------------------------- one object, per call


def _world_measurement(R_c_o, T_w_c, score, rigid_ok=None) -> tuple[np.ndarray, float]:
    """``(M = R_w_c R_c_o (3, 3), score)`` of one measurement after :meth:`OrientationMixture.add`'s checks.

    ``rigid_ok``: the compiled pre-check; where it passes, the numpy checks are skipped (they cannot fail then),
    elsewhere they run and raise as they always did. ``M`` is not yet projected onto SO(3).
    """
    R_c_o = np.asarray(R_c_o, dtype=float)
    T_w_c = np.asarray(T_w_c, dtype=float)
    fast = rigid_ok is not None and R_c_o.shape == (3, 3) and T_w_c.shape == (4, 4)
    # Contiguous copies only for the kernel: one compiled version for transposed or sliced inputs too.
    if not (fast and rigid_ok(np.ascontiguousarray(R_c_o), np.ascontiguousarray(T_w_c), 1e-5)):
        R_c_o = so3.check_rotation(R_c_o, "R_c_o")
        if R_c_o.shape != (3, 3):
            raise InputError(f"R_c_o must have shape (3, 3), got {R_c_o.shape}")
        if T_w_c.shape != (4, 4):
            raise InputError(f"T_w_c must have shape (4, 4), got {T_w_c.shape}")
        se3.check_T(T_w_c, "T_w_c")
    score = float(score)
    if not (np.isfinite(score) and score > 0.0):
        raise InputError(f"score must be a positive finite number (it is the measurement's weight), got {score}")
    return T_w_c[:3, :3] @ R_c_o, score


INCREMENTAL_MIN = 32
"""Members from which a measurement that a component accepts moves it by one Gauss-Newton step from the kept
information (the other members' gradient is zero at the last fit) instead of a refit over every member. The
component is refitted over all its members when its count has doubled since its last refit, and before any read
(:meth:`_SingleMixture.components`, :meth:`~_SingleMixture.best`), so what a caller sees is the refit's; a call
then costs the same at the 10th member as at the 2,000th."""


class _SingleMixture:
    """One object's max-mixture under :class:`MixtureBank`'s rules, at a cost per measurement that does not grow
    with the number of components.

    The bank re-measures every measurement against every component after each update (``_reassign``) and
    compares every pair of components (``_merge``): with scattered measurements, hundreds of components times
    thousands of measurements per call. Here those answers are kept and updated only where a component moved:

    * per measurement: the symmetric trace to its own component (``c_cur``) and the closest alive component
      with its trace (``near``, ``c_near``), the largest trace being the smallest angle;
    * per component: ``K = R S_sᵀ`` (its symmetric equivalents, flattened, ``(S·9,)``), and which other
      components lie within the merge distance (``close``, with the pair count ``n_close``).

    Components keep the bank's row numbering (appended, never reused): ties between equal scores and the
    order of merges depend on it. A component's Gauss-Newton runs over its members only, and for a large one
    only now and then (:data:`INCREMENTAL_MIN`).
    """

    def __init__(self, symmetries, gate_deg: float, sigma_deg: float | None):
        # The bank's constructor is where the parameters are checked and derived: the same rules, one place.
        bank = MixtureBank(symmetries, gate_deg=gate_deg, sigma_deg=sigma_deg)
        self.S = bank.S
        self.multimodal = bank.multimodal
        self.gate, self.merge = bank.gate, bank.merge
        self.info_scale, self.max_iter = bank.info_scale, bank.max_iter
        _kernels()  # compiled (or loaded) now rather than in the first add
        self.n = 0
        self.nc = 0
        self.n_alive = 0
        self.n_close = 0
        self.stale: set[int] = set()
        self.stepped: set[int] = set()  # components moved by single steps since their last refit
        self._grow_measurements(16)
        self._grow_components(8)

    # -- storage -------------------------------------------------------------

    def _grow_measurements(self, cap: int) -> None:
        n = self.n
        meas = np.tile(np.eye(3), (cap, 1, 1))
        w = np.zeros(cap)
        assign, near = np.full(cap, -1), np.full(cap, -1)
        c_near, c_cur = np.full(cap, -np.inf), np.full(cap, -np.inf)
        if n:
            meas[:n], w[:n], assign[:n] = self.meas[:n], self.w[:n], self.assign[:n]
            near[:n], c_near[:n], c_cur[:n] = self.near[:n], self.c_near[:n], self.c_cur[:n]
        self.meas, self.w, self.assign, self.near, self.c_near, self.c_cur = meas, w, assign, near, c_near, c_cur
        self.m9 = meas.reshape(cap, 9)

    def _grow_components(self, cap: int) -> None:
        nc, nS = self.nc, len(self.S)
        R = np.tile(np.eye(3), (cap, 1, 1))
        H = np.zeros((cap, 3, 3))
        info = np.zeros((cap, 3, 3))  # Σ w JᵀJ, without the σ's scale
        n_fit = np.zeros(cap, dtype=int)  # members at the last refit
        K = np.zeros((cap, 9 * nS))
        alive = np.zeros(cap, dtype=bool)
        close = np.zeros((cap, cap), dtype=bool)
        if nc:
            R[:nc], H[:nc], K[:nc], alive[:nc] = self.R[:nc], self.H[:nc], self.K[:nc], self.alive[:nc]
            info[:nc], n_fit[:nc] = self.info[:nc], self.n_fit[:nc]
            close[:nc, :nc] = self.close[:nc, :nc]
        self.R, self.H, self.K, self.alive, self.close = R, H, K, alive, close
        self.info, self.n_fit = info, n_fit
        self.R9 = R.reshape(cap, 9)

    def _set_mean(self, c: int, R: np.ndarray) -> None:
        self.R[c] = R
        self.K[c] = (R @ np.swapaxes(self.S, -1, -2)).reshape(-1)

    # -- updates -------------------------------------------------------------

    def add(self, M: np.ndarray, score: float) -> bool:
        """Add world-frame measurement ``M (3, 3)`` (a rotation) with ``score > 0`` as slot ``n``: ``MixtureBank.add``
        of one measurement. Returns whether an existing component accepted it."""
        n = self.n
        if n == len(self.w):
            self._grow_measurements(2 * n)
        self.meas[n] = M
        self.w[n] = score
        self.n = n + 1
        row = np.array([n])
        _kernels().refresh(self.m9, row, self.K, np.flatnonzero(self.alive[: self.nc]), self.near, self.c_near)
        c = int(self.near[n])
        accepted = bool(c >= 0 and _angle(self.c_near[n]) < self.gate)
        if not accepted:
            if self.nc == len(self.alive):
                self._grow_components(2 * self.nc)
            c = self.nc
            self.nc += 1
            self.n_alive += 1
            self.alive[c] = True
            self._set_mean(c, M)
        self.assign[n] = c
        if accepted and not self.multimodal and self.n_fit[c] >= INCREMENTAL_MIN:
            members = int(np.count_nonzero(self.assign[: self.n] == c))
            if members < 2 * self.n_fit[c] and self._step(c, n):
                self._reassign()
                return accepted
        self._optimise([c])
        self._reassign()
        return accepted

    def _step(self, c: int, k: int) -> bool:
        """Move component ``c`` by one Gauss-Newton step for its new member ``k``: its other members' gradient is
        taken as zero (their fit's) and their information as kept; the error is second order in the step. False
        (nothing done) where the member lies beyond 90° of the mean."""
        R_new, info = np.empty((1, 3, 3)), np.empty((3, 3))
        if not _kernels().step(self.R[c], self.m9[k], self.w[k], self.S, self.info[c], R_new[0], info):
            return False
        _kernels().polar(R_new)
        self._set_mean(c, R_new[0])
        self.info[c] = info
        self.H[c] = info * self.info_scale
        self.stepped.add(c)
        self.stale.add(c)
        self.n_close += _kernels().pairs(self.R9[: self.nc], self.K, c, self.alive, self.merge, self.close)
        return True

    def settle(self) -> None:
        """Refit the components moved by single steps over all their members (before a read)."""
        if self.stepped:
            self._optimise(sorted(self.stepped))
            self._reassign()

    def _optimise(self, comps) -> None:
        """``MixtureBank._optimise``: refit each alive component of ``comps`` to its members; drop empty ones."""
        for c in sorted({int(c) for c in comps}):
            if not self.alive[c]:
                continue
            members = np.flatnonzero(self.assign[: self.n] == c)
            if len(members) == 0:
                self._kill([c])
                continue
            R, H, cost = _kernels().gauss_newton(self.R[c][None], self.m9, members, self.w, self.S, self.max_iter, 1e-7)
            _kernels().polar(R)
            R, H = R[0], H[0]
            if self.multimodal and len(members) >= 3:
                # MixtureBank restarts from every measurement slot: a member's own measurement, or, for every
                # other slot, the mean just found. Those all give the same result; the first of them stands for
                # them, at its slot, so that the lowest cost is taken from the same place on ties.
                starts, slots = self.meas[members], members
                rest = np.flatnonzero(self.assign[: self.n] != c)
                if len(rest):
                    starts, slots = np.concatenate([starts, R[None]]), np.r_[members, rest[0]]
                R2, H2, cost2 = _kernels().gauss_newton(np.ascontiguousarray(starts), self.m9, members, self.w, self.S,
                                                    self.max_iter, 1e-7)
                _kernels().polar(R2)
                order = np.argsort(slots)
                k = order[np.argmin(cost2[order])]
                if cost2[k] < cost[0] - 1e-12:
                    R, H = R2[k], H2[k]
            self._set_mean(c, R)
            self.info[c], self.n_fit[c] = H, len(members)
            self.H[c] = H * self.info_scale
            self.stepped.discard(c)
            self.stale.add(c)
            self.n_close += _kernels().pairs(self.R9[: self.nc], self.K, c, self.alive, self.merge, self.close)

    def _flush(self) -> None:
        """Bring ``near``, ``c_near`` and ``c_cur`` up to date with the components that moved since the last call.

        Deferred to where they are read (``_reassign`` with two components or more): with one component, as
        when all measurements agree, they are never read and each call saves a pass over the measurements.
        Applying the moves one component at a time keeps each row's closest right whatever the order.
        """
        for c in sorted(self.stale):
            worse = _kernels().column(self.m9, self.n, self.K, c, self.assign, self.near, self.c_near, self.c_cur)
            if len(worse):
                self._refresh(worse)
        self.stale.clear()

    def _refresh(self, rows: np.ndarray) -> None:
        _kernels().refresh(self.m9, rows, self.K, np.flatnonzero(self.alive[: self.nc]), self.near, self.c_near)

    def _kill(self, comps) -> None:
        for c in comps:
            self.alive[c] = False
            self.n_alive -= 1
            self.stale.discard(c)
            self.stepped.discard(c)
            self.n_close += _kernels().pairs(self.R9[: self.nc], self.K, c, self.alive, self.merge, self.close)
        rows = np.flatnonzero(np.isin(self.near[: self.n], comps))
        if len(rows):
            self._refresh(rows)

    def _reassign(self, rounds: int = 3) -> None:
        """``MixtureBank._reassign``: move measurements to strictly closer components within the gate; merge."""
        if self.n_alive < 2:
            return
        for _ in range(rounds):
            changed = self._merge()
            self._flush()
            move = _kernels().moves(self.n, self.near, self.assign, self.c_near, self.c_cur, self.gate)
            if len(move):
                cur = self.assign[move]
                new = self.near[move]
                self.assign[move] = new
                self._optimise(np.r_[cur, new])
                changed = True
            if not changed:
                break

    def _merge(self) -> bool:
        """``MixtureBank._merge``: greedy over close pairs ``(a, b)``, ``a < b`` in order; the heavier one stays."""
        if self.n_alive < 2 or self.n_close == 0:
            return False
        a, b = np.nonzero(np.triu(self.close[: self.nc, : self.nc], 1))
        score = self.scores()
        merged: set[int] = set()
        touched = []
        assign = self.assign[: self.n]
        for ca, cb in zip(a.tolist(), b.tolist(), strict=True):
            if ca in merged or cb in merged:
                continue
            keep, drop = (ca, cb) if score[ca] >= score[cb] else (cb, ca)
            assign[assign == drop] = keep
            merged.add(drop)
            touched.append(keep)
        self._kill(sorted(merged))
        self._optimise(touched)
        return True

    # -- queries -------------------------------------------------------------

    def scores(self) -> np.ndarray:
        """``c_i`` per component row (0 for dead rows), ``(nc,)``; summed in slot order as the bank does."""
        c = np.bincount(self.assign[: self.n], weights=self.w[: self.n], minlength=self.nc)[: self.nc]
        return c * self.alive[: self.nc]

    def components(self) -> list[Component]:
        """``MixtureBank.components``: heaviest first."""
        self.settle()
        rows = np.flatnonzero(self.alive[: self.nc])
        if len(rows) == 0:
            return []
        c = self.scores()
        total = np.bincount(np.zeros(len(rows), dtype=int), weights=c[rows])[0]
        cov = np.linalg.inv(self.H[rows])
        cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
        # Members of every row at once: slots sorted by component (stably, so each run is in slot order).
        order = np.argsort(self.assign[: self.n], kind="stable")
        lo = np.searchsorted(self.assign[: self.n][order], rows, "left")
        hi = np.searchsorted(self.assign[: self.n][order], rows, "right")
        out = []
        for i in np.argsort(-c[rows], kind="stable"):
            r = rows[i]
            out.append(Component(R_w_o=self.R[r].copy(), weight=float(c[r] / total), cov=cov[i], score=float(c[r]),
                                 measurements=tuple(order[lo[i]: hi[i]].tolist())))
        return out

    def best(self) -> np.ndarray | None:
        """Mean ``(3, 3)`` of the heaviest component (first row on ties), ``None`` before any measurement."""
        self.settle()
        rows = np.flatnonzero(self.alive[: self.nc])
        if len(rows) == 0:
            return None
        return self.R[rows[np.argmax(self.scores()[rows])]].copy()


def _angle(trace: float) -> float:
    """:func:`symmetric_angle` from its largest trace."""
    return float(np.arccos(np.clip(0.5 * (trace - 1.0), -1.0, 1.0)))


class OrientationMixture:
    """Symmetry-aware max-mixture of Gaussians on SO(3) for one object (DESIGN §5 contract).

    >>> mix = OrientationMixture(model.symmetries, gate_deg=30)     # doctest: +SKIP
    >>> mix.add(R_c_o, T_w_c, score)                                 # doctest: +SKIP
    >>> mix.best(), [(c.R_w_o, c.weight, c.cov) for c in mix.components]  # doctest: +SKIP

    The rules are :class:`MixtureBank`'s for one object; ``add`` keeps what it learnt between calls, so that
    its cost does not grow with the number of components (``_ReferenceMixture`` is the bank itself).
    """

    def __init__(self, symmetries, gate_deg: float = 30.0, sigma_deg: float | None = None):
        """``symmetries``: ``(S, 3, 3)`` rotations (identity added first if missing) or an ``ObjectModel``.
        ``gate_deg``: acceptance gate. ``sigma_deg``: see :class:`MixtureBank`."""
        self._mix = _SingleMixture(symmetries, gate_deg, sigma_deg)

    @property
    def symmetries(self) -> np.ndarray:
        """``(S, 3, 3)`` symmetry rotations in use, identity first."""
        return self._mix.S

    @property
    def n_measurements(self) -> int:
        """Number of measurements added."""
        return self._mix.n

    def add(self, R_c_o: np.ndarray, T_w_c: np.ndarray, score: float = 1.0) -> bool:
        """Add one measurement ``R_c_o (3, 3)`` seen from camera ``T_w_c (4, 4)`` with confidence ``score > 0``.

        Returns ``True`` if an existing component accepted it, ``False`` if it opened a new one.
        Raises ``InputError`` for a non-rotation, a non-rigid pose or a score that is not a positive number;
        the mixture is then as it was.
        """
        k = _kernels()
        M, score = _world_measurement(R_c_o, T_w_c, score, k.rigid_ok)
        M = np.ascontiguousarray(M)[None]
        k.polar(M)
        return self._mix.add(M[0], score)

    @property
    def components(self) -> list[Component]:
        """The Gaussian components, heaviest first."""
        return self._mix.components()

    def best(self) -> np.ndarray:
        """``R_w_o (3, 3)`` of the heaviest component. Raises ``InputError`` before any measurement."""
        R = self._mix.best()
        if R is None:
            raise InputError("OrientationMixture.best(): no measurement added yet")
        return R

    def entropy(self) -> float:
        """Upper bound of the mixture's entropy (nats) from the component covariances (``equ_gmm_entropy``)."""
        comps = self.components
        return mixture_entropy_upper_bound(np.array([c.weight for c in comps]),
                                           np.array([c.cov for c in comps]).reshape(-1, 3, 3))


class _ReferenceMixture(OrientationMixture):
    """:class:`OrientationMixture` on a one-object :class:`MixtureBank`, as it was before it kept its answers
    between calls: slow (every call re-measures every measurement against every component) and the reference
    that the tests hold the fast one to."""

    def __init__(self, symmetries, gate_deg: float = 30.0, sigma_deg: float | None = None):
        self._bank = MixtureBank(symmetries, gate_deg=gate_deg, sigma_deg=sigma_deg)
        self._bank.add_objects(1)
        self._n = 0

    @property
    def symmetries(self) -> np.ndarray:
        return self._bank.S

    @property
    def n_measurements(self) -> int:
        return self._n

    def add(self, R_c_o: np.ndarray, T_w_c: np.ndarray, score: float = 1.0) -> bool:
        M, score = _world_measurement(R_c_o, T_w_c, score)
        M = so3.project_to_so3(M)
        acc = self._bank.add(np.array([0]), np.array([self._n]), M[None], np.array([score]))
        self._n += 1
        return bool(acc[0])

    @property
    def components(self) -> list[Component]:
        return self._bank.components(0)

    def best(self) -> np.ndarray:
        comps = self.components
        if not comps:
            raise InputError("OrientationMixture.best(): no measurement added yet")
        return comps[0].R_w_o
