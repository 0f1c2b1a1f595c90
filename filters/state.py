"""The EKF state: camera block plus features, in preallocated storage with one writer.

Layout (Davison et al. 2007 PAMI, sec. 3.1; Civera et al. 2008 TRO for inverse depth)::

    x = [ x_v (13) | y_1 (3 or 6) | y_2 | ... ]
    x_v = r_w[0:3]  q_wc[3:7] (w, x, y, z)  v_w[7:10] (m/s, world)  omega_c[10:13] (rad/s, camera)

``x`` and ``P`` live in arrays of ``capacity`` rows that grow by doubling, so adding a
feature never reallocates in steady state. Each feature owns a slice with a stable integer
id. The public ``x`` / ``P`` / ``x_v`` / ``P_vv`` are *read-only* views: only the methods of
:class:`FilterState` write them (prediction, update, add, remove, reparametrise), so no code
can add a feature without its cross-covariances (the OpenVINS ``StateHelper`` idea).
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from .downdate import compile_kernels as compile_downdate_kernels
from .downdate import downdate_in_place

CAMERA_DIM = 13
CAM = slice(0, CAMERA_DIM)


class FeatureKind(enum.Enum):
    """Parametrisation of a map feature; the value is its dimension."""

    INVERSE_DEPTH = 6  # y = (x0, y0, z0, theta, phi, rho), Montiel/Civera/Davison 2006
    XYZ = 3  # y = p_w


@dataclass(frozen=True)
class FeatureSlot:
    """Where one feature lives in the state: ``x[start : start + kind.value]``."""

    feature_id: int
    kind: FeatureKind
    start: int

    @property
    def size(self) -> int:
        return self.kind.value

    @property
    def sl(self) -> slice:
        return slice(self.start, self.start + self.kind.value)


@dataclass(frozen=True)
class _SlotTable:
    """The slots of a layout as arrays: ids, starts and sizes in state order (F,) intp,
    and the ids sorted with the state rows that hold them, for vectorised lookups."""

    ids: np.ndarray
    starts: np.ndarray
    sizes: np.ndarray
    sorted_ids: np.ndarray
    order: np.ndarray

    @staticmethod
    def of(slots: list[FeatureSlot]) -> _SlotTable:
        n = len(slots)
        ids = np.fromiter((s.feature_id for s in slots), dtype=np.intp, count=n)
        starts = np.fromiter((s.start for s in slots), dtype=np.intp, count=n)
        sizes = np.fromiter((s.kind.value for s in slots), dtype=np.intp, count=n)
        order = np.argsort(ids, kind="stable")
        return _SlotTable(_readonly(ids), _readonly(starts), _readonly(sizes),
                          _readonly(ids[order]), _readonly(order))


@njit(cache=True, nogil=True)
def _compact_in_place(P: np.ndarray, x: np.ndarray, keep: np.ndarray, n: int) -> None:
    """x[:m] = x[keep], P[:m, :m] = P[keep][:, keep] for the first n rows and columns of
    the storage (m = keep.size, ``keep`` ascending and unique), then zeros in x[m:n] and
    in P's rows and columns m:n. In place and in one pass: entry (i, j) is written from
    (keep[i], keep[j]), never before it in row-major order (keep[i] >= i, keep[j] >= j),
    so no source is overwritten before it is read; the values are copies (numpy's
    P[np.ix_(keep, keep)])."""
    m = keep.size
    for i in range(m):
        x[i] = x[keep[i]]
        src = keep[i]
        for j in range(m):
            P[i, j] = P[src, keep[j]]
    for i in range(m, n):
        x[i] = 0.0
    for i in range(m):
        for j in range(m, n):
            P[i, j] = 0.0
    for i in range(m, n):
        for j in range(n):
            P[i, j] = 0.0


def _readonly(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


class FilterState:
    """Mean ``x`` (n,) and covariance ``P`` (n, n) of the camera and its map.

    Args:
        x_v: (13,) initial camera state.
        P_vv: (13, 13) its covariance.
        capacity: initial storage rows (grows by doubling when exceeded).
        first_feature_id: id of the first feature added; a filter restarted within one
            run continues the ids so that an id names one landmark for the whole run.
    """

    def __init__(self, x_v: np.ndarray, P_vv: np.ndarray, capacity: int = 1213,
                 first_feature_id: int = 0) -> None:
        x_v = np.asarray(x_v, dtype=np.float64).reshape(CAMERA_DIM)
        P_vv = np.asarray(P_vv, dtype=np.float64).reshape(CAMERA_DIM, CAMERA_DIM)
        capacity = max(int(capacity), CAMERA_DIM)
        self._x = np.zeros(capacity)
        self._P = np.zeros((capacity, capacity))
        self._n = CAMERA_DIM
        self._x[:CAMERA_DIM] = x_v
        self._P[:CAMERA_DIM, :CAMERA_DIM] = 0.5 * (P_vv + P_vv.T)
        self._slots: list[FeatureSlot] = []
        self._by_id: dict[int, FeatureSlot] = {}
        # per-feature pixel noise std over the frame's sigma_px (noise_adaptation); 1 when
        # not set. Kept here so that every prediction of a feature carries it.
        self._noise_ratio: dict[int, float] = {}
        self._next_id = int(first_feature_id)
        self._table: _SlotTable | None = None  # array view of the slots, built on demand
        self._buffer = np.empty(0)  # scratch of _square_buffer
        self._version = 0  # counts the writes of x, P and the layout (``version``)

    # ------------------------------------------------------------------ read access
    @property
    def n(self) -> int:
        """Current state dimension."""
        return self._n

    @property
    def version(self) -> int:
        """Changes with every write of x, P, the layout or the noise ratios: terms
        computed from the state at one version hold while it is unchanged."""
        return self._version

    def _written(self) -> None:
        self._version += 1

    @property
    def capacity(self) -> int:
        return self._x.shape[0]

    @property
    def x(self) -> np.ndarray:
        """(n,) read-only view of the mean."""
        return _readonly(self._x[: self._n])

    @property
    def P(self) -> np.ndarray:
        """(n, n) read-only view of the covariance."""
        return _readonly(self._P[: self._n, : self._n])

    @property
    def x_v(self) -> np.ndarray:
        """(13,) read-only view of the camera state."""
        return _readonly(self._x[:CAMERA_DIM])

    @property
    def P_vv(self) -> np.ndarray:
        """(13, 13) read-only view of the camera covariance."""
        return _readonly(self._P[:CAMERA_DIM, :CAMERA_DIM])

    def slots(self) -> list[FeatureSlot]:
        """Feature slots in state order."""
        return list(self._slots)

    def slot(self, feature_id: int) -> FeatureSlot:
        try:
            return self._by_id[feature_id]
        except KeyError:
            raise KeyError(f"no feature with id {feature_id} in the state") from None

    def feature_ids(self) -> list[int]:
        return self._slot_table().ids.tolist()

    def feature_id_array(self) -> np.ndarray:
        """(F,) intp ids of the features in state order (read-only)."""
        return self._slot_table().ids

    def slot_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The layout as arrays in state order, read-only (F,) intp each: feature ids,
        start indices and sizes (3 XYZ, 6 inverse depth)."""
        table = self._slot_table()
        return table.ids, table.starts, table.sizes

    def pixel_noise_ratios(self, feature_ids: np.ndarray) -> np.ndarray:
        """(N,) each feature's pixel noise std over the frame-wide ``sigma_px`` (1 unless
        set by :meth:`set_pixel_noise_ratios`): its measurement noise is
        (sigma_px * ratio)^2 I."""
        if not self._noise_ratio:  # the common case: no adaptation, no lookups
            return np.ones(len(feature_ids))
        get = self._noise_ratio.get
        return np.fromiter((get(int(i), 1.0) for i in feature_ids), dtype=np.float64,
                           count=len(feature_ids))

    def set_pixel_noise_ratios(self, feature_ids: np.ndarray, ratios: np.ndarray) -> None:
        """Set the features' noise ratios ((N,) ids of features in the state, (N,) > 0)."""
        self._written()
        ratios = np.asarray(ratios, dtype=np.float64).reshape(-1)
        if ratios.shape[0] != len(feature_ids) or not np.all(ratios > 0):
            raise ValueError("need one positive noise ratio per feature")
        for fid in feature_ids:
            self.slot(int(fid))  # KeyError for an unknown id, before anything changes
        for fid, r in zip(feature_ids, ratios, strict=True):
            self._noise_ratio[int(fid)] = float(r)

    def __contains__(self, feature_id: object) -> bool:
        return feature_id in self._by_id

    @property
    def n_features(self) -> int:
        return len(self._slots)

    def feature_starts(self, feature_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Start index (N,) and size (N,) of each listed feature's slice (KeyError for an
        id not in the state)."""
        table = self._slot_table()
        ids = np.asarray(feature_ids, dtype=np.intp).reshape(-1)
        pos = np.searchsorted(table.sorted_ids, ids)
        pos = np.minimum(pos, max(table.sorted_ids.size - 1, 0))
        known = (table.sorted_ids[pos] == ids) if table.sorted_ids.size else ids != ids
        if not known.all():
            raise KeyError(f"no feature with id {int(ids[~known][0])} in the state")
        row = table.order[pos]
        return table.starts[row], table.sizes[row]

    def _square_buffer(self, n: int) -> np.ndarray:
        """A C-contiguous (n, n) scratch array, reused while n fits (contents undefined)."""
        if self._buffer.size < n * n:
            self._buffer = np.empty(max(n * n, 2 * self._buffer.size))
        return self._buffer[: n * n].reshape(n, n)

    def _slot_table(self) -> _SlotTable:
        """The slots as arrays, rebuilt after the layout changed (``_layout_changed``)."""
        if self._table is None:
            self._table = _SlotTable.of(self._slots)
        return self._table

    def _layout_changed(self) -> None:
        self._table = None

    @property
    def next_feature_id(self) -> int:
        """The id the next added feature will get."""
        return self._next_id

    def copy(self) -> FilterState:
        """A deep copy (for tests and what-if evaluation)."""
        other = FilterState(self.x_v, self.P_vv, capacity=self.capacity)
        other._x[: self._n] = self._x[: self._n]
        other._P[: self._n, : self._n] = self._P[: self._n, : self._n]
        other._n = self._n
        other._slots = list(self._slots)
        other._by_id = dict(self._by_id)
        other._noise_ratio = dict(self._noise_ratio)
        other._next_id = self._next_id
        other._table = self._table  # immutable: the copy has the same layout
        return other

    def camera_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of x_v (13,) and the camera rows of P (13, n): everything a prediction
        changes (it touches only camera rows and columns), for :meth:`restore_camera_rows`.
        Far cheaper than :meth:`copy` for undoing a prediction (Liu et al. 2014 re-predict)."""
        return self._x[:CAMERA_DIM].copy(), self._P[:CAMERA_DIM, : self._n].copy()

    def restore_camera_rows(self, x_v: np.ndarray, P_v_rows: np.ndarray) -> None:
        """Undo predictions: put back what :meth:`camera_rows` returned. The layout must
        not have changed since."""
        self._written()
        if P_v_rows.shape != (CAMERA_DIM, self._n):
            raise ValueError("the state layout changed since camera_rows() was taken")
        self._x[:CAMERA_DIM] = x_v
        self._P[:CAMERA_DIM, : self._n] = P_v_rows
        self._P[: self._n, :CAMERA_DIM] = P_v_rows.T

    # ------------------------------------------------------------------ storage
    def _reserve(self, n_needed: int) -> None:
        cap = self.capacity
        if n_needed <= cap:
            return
        while cap < n_needed:
            cap *= 2
        x = np.zeros(cap)
        P = np.zeros((cap, cap))
        x[: self._n] = self._x[: self._n]
        P[: self._n, : self._n] = self._P[: self._n, : self._n]
        self._x, self._P = x, P

    def _resize_block(self, start: int, old_size: int, new_size: int) -> None:
        """Make the block at ``start`` ``new_size`` wide, shifting everything after it.
        Contents of the (new) block are left undefined; slots after it are shifted."""
        self._written()
        shift = new_size - old_size
        if shift == 0:
            return
        n = self._n
        if shift < 0:  # drop the block's last -shift rows and columns, in place
            keep = np.r_[0 : start + new_size, start + old_size : n].astype(np.intp)
            _compact_in_place(self._P, self._x, keep, n)
            self._n = n + shift
        else:
            self._reserve(n + shift)
            tail_old = slice(start + old_size, n)
            tail_new = slice(start + new_size, n + shift)
            # numpy copies overlapping slices correctly (it buffers when memory overlaps)
            self._x[tail_new] = self._x[tail_old]
            self._P[tail_new, :n] = self._P[tail_old, :n]
            self._P[: n + shift, tail_new] = self._P[: n + shift, tail_old]
            self._n = n + shift
        moved = []
        for s in self._slots:
            if s.start > start:
                s = FeatureSlot(s.feature_id, s.kind, s.start + shift)
                self._by_id[s.feature_id] = s
            moved.append(s)
        self._slots = moved
        self._layout_changed()

    # ------------------------------------------------------------------ writers
    def add_feature(
        self,
        kind: FeatureKind,
        y: np.ndarray,
        dy_dxv: np.ndarray,
        dy_dm: np.ndarray,
        R_m: np.ndarray,
    ) -> int:
        """Append a feature ``y = g(x_v, m)`` initialised from the camera and a measurement.

        Covariances (first order, Davison 2007 sec. 3.6 / Civera 2008 sec. III-C)::

            P_yy      = J_v P_vv J_v^T + J_m R_m J_m^T
            P_y,rest  = J_v P_v,rest

        Args:
            kind: parametrisation, ``y`` has ``kind.value`` = k entries.
            y: (k,) feature mean.
            dy_dxv: (k, 13) Jacobian with respect to the camera state.
            dy_dm: (k, m) Jacobian with respect to the measurement / prior m.
            R_m: (m, m) covariance of m.
        Returns:
            the new feature's stable id.
        """
        self._written()
        k = kind.value
        y = np.asarray(y, dtype=np.float64).reshape(k)
        J_v = np.asarray(dy_dxv, dtype=np.float64).reshape(k, CAMERA_DIM)
        J_m = np.asarray(dy_dm, dtype=np.float64).reshape(k, -1)
        R_m = np.asarray(R_m, dtype=np.float64).reshape(J_m.shape[1], J_m.shape[1])
        n = self._n
        self._reserve(n + k)
        cross = J_v @ self._P[:CAMERA_DIM, :n]  # (k, n)
        P_yy = cross[:, :CAMERA_DIM] @ J_v.T + J_m @ R_m @ J_m.T
        new = slice(n, n + k)
        self._x[new] = y
        self._P[new, :n] = cross
        self._P[:n, new] = cross.T
        self._P[new, new] = 0.5 * (P_yy + P_yy.T)
        self._n = n + k
        fid = self._next_id
        self._next_id += 1
        slot = FeatureSlot(fid, kind, n)
        self._slots.append(slot)
        self._by_id[fid] = slot
        self._layout_changed()
        return fid

    def add_feature_with_covariance(self, kind: FeatureKind, y: np.ndarray,
                                    P_yy: np.ndarray) -> int:
        """Append a feature known independently of the state (e.g. a target corner with
        surveyed coordinates): zero cross-covariance, covariance ``P_yy`` (k, k)."""
        k = kind.value
        return self.add_feature(kind, y, np.zeros((k, CAMERA_DIM)), np.eye(k), P_yy)

    def remove_feature(self, feature_id: int) -> None:
        """Delete a feature and its rows/columns (marginalisation of a Gaussian)."""
        self._written()
        slot = self.slot(feature_id)
        self._resize_block(slot.start, slot.size, 0)
        self._slots = [s for s in self._slots if s.feature_id != feature_id]
        del self._by_id[feature_id]
        self._layout_changed()
        self._noise_ratio.pop(feature_id, None)

    def remove_features(self, feature_ids: list[int]) -> None:
        """Delete several features at once: one compaction of x and P instead of one
        shift of everything behind each removed block (O(n^2) memory traffic each)."""
        self._written()
        gone = {int(f) for f in feature_ids}
        if not gone:
            return
        for fid in gone:
            self.slot(fid)  # KeyError names an unknown id before anything changes
        n = self._n
        keep_slots = [s for s in self._slots if s.feature_id not in gone]
        keep = np.concatenate(
            [np.arange(CAMERA_DIM)] + [np.arange(s.start, s.start + s.size) for s in keep_slots]
        )
        m = keep.size
        _compact_in_place(self._P, self._x, keep.astype(np.intp), n)
        self._n = m
        self._slots = []
        start = CAMERA_DIM
        for s in keep_slots:
            moved = FeatureSlot(s.feature_id, s.kind, start)
            self._slots.append(moved)
            self._by_id[s.feature_id] = moved
            start += s.size
        self._layout_changed()
        for fid in gone:
            del self._by_id[fid]
            self._noise_ratio.pop(fid, None)

    def reparametrise(
        self, feature_id: int, kind: FeatureKind, y_new: np.ndarray, dynew_dy: np.ndarray
    ) -> None:
        """Replace feature ``y`` by ``y_new = g(y)`` in place (e.g. inverse depth -> XYZ,
        Civera 2008 sec. VI), keeping its id and position in the state.

        ``P_new,rest = J P_y,rest`` and ``P_new,new = J P_yy J^T`` with J = dynew_dy (k2, k).
        """
        self._written()
        slot = self.slot(feature_id)
        k, k2 = slot.size, kind.value
        J = np.asarray(dynew_dy, dtype=np.float64).reshape(k2, k)
        y_new = np.asarray(y_new, dtype=np.float64).reshape(k2)
        n = self._n
        rows = J @ self._P[slot.sl, :n]  # (k2, n)
        P_new = rows[:, slot.sl] @ J.T
        self._resize_block(slot.start, k, k2)
        n2 = self._n
        a, b = slot.start, slot.start + k2  # the new block; the rest before and after it
        new = slice(a, b)
        self._x[new] = y_new
        self._P[new, :a] = rows[:, :a]
        self._P[new, b:n2] = rows[:, a + k : n]
        self._P[:a, new] = rows[:, :a].T
        self._P[b:n2, new] = rows[:, a + k : n].T
        self._P[new, new] = 0.5 * (P_new + P_new.T)
        new_slot = FeatureSlot(feature_id, kind, slot.start)
        self._by_id[feature_id] = new_slot
        self._slots = [new_slot if s.feature_id == feature_id else s for s in self._slots]
        self._layout_changed()

    def reparametrise_many(
        self, changes: Sequence[tuple[int, FeatureKind, np.ndarray, np.ndarray]]
    ) -> None:
        """Several :meth:`reparametrise` calls ``(feature_id, kind, y_new, dynew_dy)``, in
        the order given, with one compaction of x and P instead of one per feature.

        Each feature's new rows J P_y,rest are formed and written where its block starts
        as :meth:`reparametrise` does, but the rows its block gives up stay in place
        (unread by the later features: J reads only its own block, and what the others
        write there is dropped) until one compaction drops all of them at the end. Every
        entry is the same product as in the one-by-one form (``tests/test_conversion_compaction.py``
        compares the two). A change that widens a block runs one by one."""
        if not changes:
            return
        ids = [fid for fid, _, _, _ in changes]
        if len(set(ids)) != len(ids):
            raise ValueError("a feature is reparametrised twice")
        if any(kind.value > self.slot(fid).size for fid, kind, _, _ in changes):
            for change in changes:
                self.reparametrise(*change)
            return
        self._written()
        n = self._n
        P, x = self._P, self._x
        kinds: dict[int, FeatureKind] = {}
        dead = np.zeros(n, dtype=bool)  # rows and columns given up
        for feature_id, kind, y_new, dynew_dy in changes:
            slot = self.slot(feature_id)
            k, k2 = slot.size, kind.value
            J = np.asarray(dynew_dy, dtype=np.float64).reshape(k2, k)
            a, e = slot.start, slot.start + k  # the old block; the new one is a : a + k2
            rows = J @ P[a:e, :n]  # (k2, n)
            P_new = rows[:, a:e] @ J.T
            new = slice(a, a + k2)
            x[new] = np.asarray(y_new, dtype=np.float64).reshape(k2)
            P[new, :a] = rows[:, :a]
            P[new, e:n] = rows[:, e:n]
            P[:a, new] = rows[:, :a].T
            P[e:n, new] = rows[:, e:n].T
            P[new, new] = 0.5 * (P_new + P_new.T)
            dead[a + k2:e] = True
            kinds[feature_id] = kind
        keep = np.flatnonzero(~dead).astype(np.intp)
        _compact_in_place(P, x, keep, n)
        self._n = keep.size
        start = CAMERA_DIM
        slots = []
        for s in self._slots:
            kind = kinds.get(s.feature_id, s.kind)
            moved = FeatureSlot(s.feature_id, kind, start)
            slots.append(moved)
            self._by_id[s.feature_id] = moved
            start += kind.value
        self._slots = slots
        self._layout_changed()

    def apply_change_of_coordinates(self, x_new: np.ndarray, J: np.ndarray) -> None:
        """A change of coordinates of the whole state: x <- x_new (n,), P <- J P J^T with
        J (n, n) the Jacobian of the map (e.g. a change of world frame,
        ``change_of_frame.py``). The layout (slots, ids) is unchanged."""
        self._written()
        n = self._n
        x_new = np.asarray(x_new, dtype=np.float64).reshape(n)
        J = np.asarray(J, dtype=np.float64).reshape(n, n)
        P = J @ self._P[:n, :n] @ J.T
        self._x[:n] = x_new
        self._P[:n, :n] = 0.5 * (P + P.T)

    def replace_velocity_prior(self, v_w: np.ndarray, omega_c: np.ndarray,
                               P_vel: np.ndarray) -> None:
        """Replace the camera's velocity (v_w (3,), omega_c (3,)) by an independent prior
        with covariance ``P_vel`` (6, 6), v_w first: the rows and columns of x_v[7:13]
        get zero cross-covariance with the rest of the state. Meant for a velocity that
        has not been predicted or updated since the map started (then it is correlated
        with nothing and this replaces one prior by another, first_motion)."""
        self._written()
        P_vel = np.asarray(P_vel, dtype=np.float64).reshape(6, 6)
        vel = slice(7, CAMERA_DIM)
        n = self._n
        self._x[7:10] = np.asarray(v_w, dtype=np.float64).reshape(3)
        self._x[10:13] = np.asarray(omega_c, dtype=np.float64).reshape(3)
        self._P[vel, :n] = 0.0
        self._P[:n, vel] = 0.0
        self._P[vel, vel] = 0.5 * (P_vel + P_vel.T)

    def apply_camera_transition(
        self, x_v_new: np.ndarray, F: np.ndarray, Q: np.ndarray
    ) -> None:
        """Prediction: x_v <- x_v_new, P_vv <- F P_vv F^T + Q, P_vy <- F P_vy.

        Only the camera rows and columns change (Davison 2007 sec. 3.4): the map is static.
        F, Q: (13, 13).
        """
        self._written()
        n = self._n
        self._x[:CAMERA_DIM] = x_v_new
        P = self._P
        if n > CAMERA_DIM:
            P_vy = F @ P[:CAMERA_DIM, CAMERA_DIM:n]
            P[:CAMERA_DIM, CAMERA_DIM:n] = P_vy
            P[CAMERA_DIM:n, :CAMERA_DIM] = P_vy.T
        P_vv = F @ P[:CAMERA_DIM, :CAMERA_DIM] @ F.T + Q
        P[:CAMERA_DIM, :CAMERA_DIM] = 0.5 * (P_vv + P_vv.T)

    def apply_update(
        self, dx: np.ndarray, P_new: np.ndarray | None = None,
        *, downdate: np.ndarray | None = None,
    ) -> None:
        """Correct the mean ``x += dx`` (n,) and replace the covariance.

        Either ``P_new`` (n, n) is given, or ``downdate`` B (n, m) with
        ``P <- P - B B^T`` computed in place (the Kalman form P - W S W^T with
        B = W L, S = L L^T), or neither (mean only). P stays exactly symmetric.
        """
        self._written()
        if P_new is not None and downdate is not None:
            raise ValueError("give either P_new or downdate, not both")
        n = self._n
        self._x[:n] += np.asarray(dx, dtype=np.float64).reshape(n)
        P = self._P[:n, :n]
        if downdate is not None and P_new is None:
            # P is kept exactly symmetric by every writer of this class, and numpy routes
            # B @ B.T to BLAS syrk, whose result is exactly symmetric too; their difference
            # is then exactly symmetric element by element, so no symmetrisation pass
            # (which costs as much as the product itself at n ~ 600) is needed here.
            # The product goes to a buffer kept across updates: a fresh n x n array
            # costs a page fault per 4 KiB on every update.
            B = np.asarray(downdate, dtype=np.float64)
            if downdate_in_place(self._P, n, B):  # BLAS syrk into P (``downdate``)
                return
            BBt = self._square_buffer(n)
            np.matmul(B, B.T, out=BBt)
            P -= BBt
            return
        if P_new is None:
            return
        P[...] = P_new
        # symmetrise a caller-supplied P: rounding in its products leaves an O(eps) skew
        # part that would otherwise grow over thousands of updates
        P += P.T
        P *= 0.5


def compile_kernels() -> None:
    """Load (or compile) the state's numba kernel now (the first call in a process costs
    numba's start-up and the cache load)."""
    P, x = np.eye(4), np.ones(4)
    _compact_in_place(P, x, np.array([0, 2], dtype=np.intp), 4)
    compile_downdate_kernels()
