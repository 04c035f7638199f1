"""Global fused map: keyframe pointmaps in their own frames, fused by voxel hashing in the world.

Two layers:

* keyframes: each keeps its canonical pointmap ``(H, W, 3)`` and confidence ``(H, W)`` in its
  own frame, with its pose ``S_wk`` (``sim3`` convention). A new prediction of the same keyframe
  is averaged in, MASt3R-SLAM style: ``X <- (C X + C' X') / (C + C')``, ``C <- C + C'``.
* the world map: a voxel hash (``voxel_size`` in world units) whose cells hold the
  confidence-weighted sum of the keyframe points in them; a cell's point is the weighted mean,
  its confidence the total weight. Pixels below ``min_conf``, flying pixels (a relative depth
  jump to a neighbour above ``max_depth_jump``) and cells whose total weight is below
  ``min_weight`` (at export) are rejected.

Sums are additive, so a keyframe's contribution can be taken out exactly: when a pose moves
(``set_poses``) or a keyframe's pointmap changes, only that keyframe is re-fused (its old
contribution subtracted, the new one added). The world map's memory is bounded by the occupied
volume: fusing the same place again only changes weights, emptied cells are freed (their slots
reused), and the log of removed keys (for deltas) is dropped once the delta consumer has been
sent it, or after ``tombstone_versions`` versions.

The hash lookups and the accumulation are compiled loops (numba), the rest is numpy.

Every change bumps ``version`` and stamps the cells it touched; ``delta(since)`` gives the cells
added or changed and the cells removed since a version, for publishing (a late joiner takes
``delta(0)``, or ``points()``). ``to_ply_bytes()`` gives the map as a binary little-endian PLY
(``x y z confidence``, float32) for the caller to write atomically (``io.files``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numba
import numpy as np

from ..ply import encode_ply
from .sim3 import Sim3

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


@dataclass(frozen=True)
class FusionConfig:
    """Voxel size (world units) and the rejection thresholds."""

    voxel_size: float = 0.02
    min_conf: float = 1.5  # pixels below are not fused
    max_depth_jump: float | None = 0.1  # relative depth step to a neighbour that marks a flying pixel
    min_weight: float = 0.0  # cells with less total confidence are not exported
    move_tolerance: float = 0.1  # re-fuse a keyframe when some point of it moves > this * voxel_size
    tombstone_versions: int = 100  # removals are remembered this many versions (for deltas)


@dataclass(frozen=True)
class MapDelta:
    """Changes between version ``since`` and ``version``.

    ``keys`` (k,) int64 identify cells (stable while they exist), with their current ``points``
    (k, 3) float32 and ``conf`` (k,) float32; ``removed`` (r,) int64 are cells gone since. With
    ``full`` the receiver must first clear its copy (``since`` predates what is remembered).
    """

    since: int
    version: int
    full: bool
    keys: np.ndarray
    points: np.ndarray
    conf: np.ndarray
    removed: np.ndarray


def voxel_keys(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Packed int64 cell keys of ``points`` (N, 3), and the mask of points inside the key range."""
    ijk = np.floor(points * points.dtype.type(1.0 / voxel_size)).astype(np.int64)
    ijk += _OFFSET
    ok = np.ones(len(ijk), bool)
    if len(ijk) and (ijk.min() < 0 or ijk.max() > _MASK):  # rare: points beyond +-2^20 voxels
        ok = ((ijk >= 0) & (ijk <= _MASK)).all(axis=1)
        ijk = ijk[ok]
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2], ok


def key_centres(keys: np.ndarray, voxel_size: float) -> np.ndarray:
    """World coordinates of the centres of cells (inverse of ``voxel_keys``)."""
    ijk = np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1)
    return ((ijk - _OFFSET) + 0.5) * voxel_size


def aggregate(keys: np.ndarray, weights: np.ndarray, points: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per unique key: ``(keys, sum w, sum w * p (3, k), count)``, keys sorted."""
    u, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    w = weights.astype(np.float64)
    sw = np.bincount(inv, w, len(u))
    swx = np.stack([np.bincount(inv, w * points[:, j], len(u)) for j in range(3)])
    return u, sw, swx, counts


def downsample(points: np.ndarray, weights: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean point and total weight per cell of ``voxel_size``: ``(P (k,3) f32, w (k,) f32)``."""
    points = np.asarray(points)
    keys, ok = voxel_keys(points, voxel_size)
    _, sw, swx, _ = aggregate(keys, np.asarray(weights)[ok], points[ok])
    return (swx / sw).T.astype(np.float32), sw.astype(np.float32)


_EMPTY, _DELETED = -1, -2
_MUL = np.uint64(0x9E3779B97F4A7C15)


@numba.njit(cache=True, nogil=True)
def _home(key, size):  # pragma: no cover - compiled
    """Multiplicative hash mapped onto [0, size) (Lemire's multiply-shift range reduction)."""
    h = (np.uint64(key) * _MUL) >> np.uint64(32)
    return np.int64((h * np.uint64(size)) >> np.uint64(32))


@numba.njit(cache=True, nogil=True)
def _find(hkeys, hslots, keys, slots, positions):  # pragma: no cover - compiled
    """Slot and hash position of each key (-1 where absent); linear probing."""
    size = hkeys.shape[0]
    for i in range(keys.shape[0]):
        key = keys[i]
        p = _home(key, size)
        slots[i] = -1
        positions[i] = -1
        while True:
            hk = hkeys[p]
            if hk == key:
                slots[i] = hslots[p]
                positions[i] = p
                break
            if hk == _EMPTY:
                break
            p = p + 1 if p + 1 < size else 0


@numba.njit(cache=True, nogil=True)
def _find_or_reserve(hkeys, hslots, keys, start, limit, slots, new_keys, new_positions):  # pragma: no cover
    """Slots of ``keys[start:]``; an absent key is entered with a placeholder ``-(n+1)`` (n-th new).

    Stops before the ``limit``-th new key. Returns ``(keys done, new keys, tombstones reused)``;
    the caller turns placeholders into slots.
    """
    size = hkeys.shape[0]
    n_new = 0
    reused = 0
    for i in range(start, keys.shape[0]):
        key = keys[i]
        p = _home(key, size)
        tomb = -1
        while True:
            hk = hkeys[p]
            if hk == key:
                slots[i] = hslots[p]
                break
            if hk == _DELETED and tomb < 0:
                tomb = p
            if hk == _EMPTY:
                if n_new == limit:
                    return i, n_new, reused
                if tomb >= 0:
                    p = tomb
                    reused += 1
                hkeys[p] = key
                hslots[p] = -(n_new + 1)
                new_keys[n_new] = key
                new_positions[n_new] = p
                slots[i] = -(n_new + 1)
                n_new += 1
                break
            p = p + 1 if p + 1 < size else 0
    return keys.shape[0], n_new, reused


@numba.njit(cache=True, nogil=True)
def _scatter(slots, weights, points, sign, version, w, wx, count, cell_version, dead):  # pragma: no cover
    """Add (``sign`` +1) or take out (-1) weighted points; collects cells emptied into ``dead``."""
    n_dead = 0
    for i in range(slots.shape[0]):
        s = slots[i]
        wi = np.float64(weights[i]) * sign
        w[s] += wi
        wx[s, 0] += wi * points[i, 0]
        wx[s, 1] += wi * points[i, 1]
        wx[s, 2] += wi * points[i, 2]
        count[s] += sign
        cell_version[s] = version
        if sign < 0 and count[s] == 0:
            dead[n_dead] = s
            n_dead += 1
    return n_dead


class _VoxelTable:
    """Cells in slot arrays (freed slots reused), a hash from key to slot and a removal log.

    The hash is open addressing with linear probing in compiled loops; its load (live keys plus
    tombstones) stays <= 1/2: inserting stops there, the table is rebuilt (see ``_rehash``) and
    goes on.
    """

    def __init__(self) -> None:
        self.keys = np.zeros(0, np.int64)
        self.w = np.zeros(0, np.float64)
        self.wx = np.zeros((0, 3), np.float64)
        self.count = np.zeros(0, np.int64)
        self.version = np.zeros(0, np.int64)
        self._used = 0  # slots ever handed out (high-water mark)
        self._free = np.zeros(0, np.int64)
        self._hkeys = np.full(1 << 12, _EMPTY, np.int64)
        self._hslots = np.zeros(1 << 12, np.int32)
        self._live = 0
        self._tombs = 0
        self._log: list[tuple[int, np.ndarray]] = []  # (version, keys removed then)

    def __len__(self) -> int:
        return self._live

    def nbytes(self) -> int:
        arrays = (self.keys, self.w, self.wx, self.count, self.version, self._free, self._hkeys, self._hslots)
        return sum(a.nbytes for a in arrays) + sum(k.nbytes for _, k in self._log)

    def live_slots(self) -> np.ndarray:
        return np.flatnonzero(self.count[: self._used] > 0)

    def find(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(slots, hash positions)`` of keys, -1 where absent."""
        slots, pos = np.empty(len(keys), np.int64), np.empty(len(keys), np.int64)
        _find(self._hkeys, self._hslots, keys, slots, pos)
        return slots, pos

    def _rehash(self) -> None:
        """Rebuild at load 0.4 of the live keys (a 1.25x growth at load 1/2), dropping tombstones."""
        keep = self._hkeys >= 0
        keys, slots = self._hkeys[keep], self._hslots[keep]
        self._hkeys = np.full(max(1 << 12, int(2.5 * self._live) + 1), _EMPTY, np.int64)
        self._hslots = np.zeros(len(self._hkeys), np.int32)
        found = np.empty(len(keys), np.int64)
        new_keys, new_pos = np.empty(len(keys), np.int64), np.empty(len(keys), np.int64)
        _find_or_reserve(self._hkeys, self._hslots, keys, 0, len(keys), found, new_keys, new_pos)
        self._hslots[new_pos] = slots
        self._tombs = 0

    def _insert(self, keys: np.ndarray) -> np.ndarray:
        """Slots of keys, new cells made for absent ones; the hash load stays <= 1/2."""
        n = len(keys)
        slots = np.empty(n, np.int64)
        new_keys, new_pos = np.empty(n, np.int64), np.empty(n, np.int64)
        start = 0
        while start < n:
            limit = len(self._hkeys) // 2 - self._live - self._tombs
            if limit <= 0:
                self._rehash()
                continue
            done, n_new, reused = _find_or_reserve(self._hkeys, self._hslots, keys, start, limit,
                                                   slots, new_keys, new_pos)
            self._tombs -= reused
            self._live += n_new
            fresh = self._allocate(n_new)
            self.keys[fresh] = new_keys[:n_new]
            self.w[fresh] = 0.0
            self.wx[fresh] = 0.0
            self.count[fresh] = 0
            self._hslots[new_pos[:n_new]] = fresh
            part = slots[start:done]
            placeholder = part < 0
            part[placeholder] = fresh[-part[placeholder] - 1]
            start = done
        return slots

    def _allocate(self, n: int) -> np.ndarray:
        reuse = self._free[len(self._free) - min(n, len(self._free)):]
        self._free = self._free[: len(self._free) - len(reuse)]
        fresh = n - len(reuse)
        if self._used + fresh > len(self.keys):
            cap = len(self.keys)
            new = max(cap + cap // 2, self._used + fresh, 1024)
            for name in ("keys", "w", "wx", "count", "version"):
                old = getattr(self, name)
                arr = np.zeros((new,) + old.shape[1:], old.dtype)
                arr[: self._used] = old[: self._used]
                setattr(self, name, arr)
        slots = np.concatenate([reuse, np.arange(self._used, self._used + fresh)])
        self._used += fresh
        return slots

    def accumulate(self, keys: np.ndarray, weights: np.ndarray, points: np.ndarray, sign: int,
                   version: int) -> None:
        """Add points (``sign=+1``) or take out (``-1``) points exactly as they were added."""
        n = len(keys)
        if n == 0:
            return
        if sign > 0:
            slots = self._insert(keys)
        else:
            slots = self.find(keys)[0]
            if (slots < 0).any():
                raise RuntimeError("fusion map: taking out points that were never added")
        dead = np.empty(n if sign < 0 else 0, np.int64)
        n_dead = _scatter(slots, weights, points, sign, version, self.w, self.wx, self.count, self.version, dead)
        if n_dead:  # emptied cells: freed (zeroed when handed out again)
            dead = dead[:n_dead]
            gone = self.keys[dead]
            self._hkeys[self.find(gone)[1]] = _DELETED
            self._live -= n_dead
            self._tombs += n_dead
            self._free = np.concatenate([self._free, dead])
            self._log.append((version, gone))

    def removed_since(self, since: int) -> np.ndarray:
        """Keys removed after version ``since`` that are not live now (sorted)."""
        chunks = [k for v, k in self._log if v > since]
        if not chunks:
            return np.zeros(0, np.int64)
        gone = np.unique(np.concatenate(chunks))
        return gone[self.find(gone)[0] < 0]

    def forget_removals(self, upto: int) -> None:
        """Drop the removal log up to and including version ``upto``."""
        self._log = [(v, k) for v, k in self._log if v > upto]


@dataclass
class _Keyframe:
    pts: np.ndarray  # (H, W, 3) float32, own frame
    conf: np.ndarray  # (H, W) float32
    pose: Sim3  # the pose its current contribution was fused with
    fused: np.ndarray  # flat indices of the pixels that are fused (FusionMap.valid)
    corners: np.ndarray  # (8, 3): its finite points' bounding box corners, own frame ((0, 3) if none)


def _box_corners(pts: np.ndarray) -> np.ndarray:
    """The 8 corners of the bounding box of a pointmap's finite points ``(8, 3)``; ``(0, 3)`` if none.
    Kept with the keyframe: :meth:`FusionMap.set_poses` tests every moved keyframe against them."""
    ok = np.isfinite(pts).all(-1)
    if not ok.any():
        return np.zeros((0, 3))
    lo, hi = pts[ok].min(0), pts[ok].max(0)
    return np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T.astype(np.float64)


@dataclass
class FusionMap:
    """Keyframe pointmaps and the voxel-hashed world map built from them (module docstring)."""

    config: FusionConfig = field(default_factory=FusionConfig)

    def __post_init__(self) -> None:
        self._table = _VoxelTable()
        self._keyframes: dict[int, _Keyframe] = {}
        self.version = 0
        self._forgotten = 0  # a delta since a version before this is full (removals forgotten)

    # --- keyframes ----------------------------------------------------------------------------

    @property
    def keyframes(self) -> list[int]:
        return sorted(self._keyframes)

    def __contains__(self, kf: int) -> bool:
        return kf in self._keyframes

    def pose(self, kf: int) -> Sim3:
        """A keyframe's pose ``S_wk``."""
        return self._keyframes[kf].pose

    def keyframe(self, kf: int) -> tuple[np.ndarray, np.ndarray, Sim3]:
        """``(pts, conf, pose)`` of a keyframe (its canonical pointmap, own frame; copies)."""
        k = self._keyframes[kf]
        return k.pts.copy(), k.conf.copy(), k.pose

    @staticmethod
    def _checked(pts: np.ndarray, conf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pts = np.asarray(pts, dtype=np.float32)
        conf = np.asarray(conf, dtype=np.float32)
        if pts.ndim != 3 or pts.shape[2] != 3 or conf.shape != pts.shape[:2]:
            raise ValueError(f"fusion map: expected pts (H, W, 3) and conf (H, W), got {pts.shape} and {conf.shape}")
        return pts, conf

    def add_keyframe(self, kf: int, pts: np.ndarray, conf: np.ndarray, pose: Sim3) -> None:
        """Store a keyframe's pointmap (own frame) and fuse it with its pose ``S_wk``."""
        if kf in self._keyframes:
            raise ValueError(f"keyframe {kf} is already in the map (use update_keyframe or set_poses)")
        pts, conf = self._checked(pts, conf)
        k = self._keyframe(pts.copy(), conf.copy(), pose)
        self._commit([(None, k)])
        self._keyframes[kf] = k

    def update_keyframe(self, kf: int, pts: np.ndarray, conf: np.ndarray) -> None:
        """Average a new prediction of a keyframe's pointmap (same pixels, same scale) into it."""
        old = self._keyframes[kf]
        pts, conf = self._checked(pts, conf)
        if pts.shape != old.pts.shape:
            raise ValueError(f"keyframe {kf}: update of shape {pts.shape}, stored {old.pts.shape}")
        ok = np.isfinite(pts).all(-1) & np.isfinite(conf) & (conf > 0)
        c_new = np.where(ok, conf, 0.0).astype(np.float32)
        total = old.conf + c_new
        mix = np.divide(c_new, total, out=np.zeros_like(total), where=total > 0)[..., None]
        new_pts = np.where(ok[..., None], old.pts + mix * (np.nan_to_num(pts) - old.pts), old.pts)
        self._swap(kf, self._keyframe(new_pts.astype(np.float32), total, old.pose))

    def replace_keyframe(self, kf: int, pts: np.ndarray, conf: np.ndarray, pose: Sim3) -> None:
        """A keyframe's pointmap (own frame) replaced, e.g. densified again after its landmarks
        were refined, and fused at ``pose``."""
        pts, conf = self._checked(pts, conf)
        self._swap(kf, self._keyframe(pts.copy(), conf.copy(), pose))

    def _swap(self, kf: int, new: _Keyframe) -> None:
        """Keyframe ``kf`` becomes ``new`` in one version: the new points are added before the old
        are taken out, since most stay in their cells (see ``_commit``'s ``add_first``)."""
        self._commit([(self._keyframes[kf], new)], add_first=True)
        self._keyframes[kf] = new

    def remove_keyframe(self, kf: int) -> None:
        """Take a keyframe and its contribution out of the map."""
        self._commit([(self._keyframes.pop(kf), None)])

    def set_poses(self, poses: dict[int, Sim3]) -> list[int]:
        """New poses (e.g. after a pose-graph update); re-fuses only keyframes that moved.

        A keyframe is re-fused when some point of its bounding box moves by more than
        ``move_tolerance * voxel_size``. Returns the re-fused keyframes.
        """
        tol = self.config.move_tolerance * self.config.voxel_size
        moved = [kf for kf, S in poses.items()
                 if kf in self._keyframes and self._displacement(self._keyframes[kf], S) > tol]
        changes = [(self._keyframes[kf], replace(self._keyframes[kf], pose=poses[kf])) for kf in moved]
        if changes:
            self._commit(changes)
            for kf, (_, new) in zip(moved, changes):
                self._keyframes[kf] = new
        return moved

    @staticmethod
    def _displacement(k: _Keyframe, pose: Sim3) -> float:
        """Largest displacement of the keyframe's bounding box corners between its and a new pose."""
        if not len(k.corners):
            return 0.0
        return float(np.linalg.norm(pose.apply(k.corners) - k.pose.apply(k.corners), axis=1).max())

    # --- fusing -------------------------------------------------------------------------------

    def valid(self, pts: np.ndarray, conf: np.ndarray) -> np.ndarray:
        """Pixels that are fused: confident, finite, in front, not flying pixels."""
        z = pts[..., 2]
        ok = (conf >= self.config.min_conf) & np.isfinite(pts).all(-1) & (z > 0)
        jump = self.config.max_depth_jump
        if jump is not None:
            zp = np.pad(np.where(ok, z, np.nan), 1, mode="edge")
            centre = zp[1:-1, 1:-1]
            with np.errstate(invalid="ignore"):
                for nb in (zp[:-2, 1:-1], zp[2:, 1:-1], zp[1:-1, :-2], zp[1:-1, 2:]):
                    ok &= ~(np.abs(nb - centre) > jump * centre)
        return ok

    def _keyframe(self, pts: np.ndarray, conf: np.ndarray, pose: Sim3) -> _Keyframe:
        return _Keyframe(pts, conf, pose, np.flatnonzero(self.valid(pts, conf)), _box_corners(pts))

    def _world(self, k: _Keyframe) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The keyframe's fused points in the world: ``(keys, weights, points)``."""
        pts = k.pose.apply(np.take(k.pts.reshape(-1, 3), k.fused, axis=0))  # float32, deterministic
        conf = np.take(k.conf.reshape(-1), k.fused)
        keys, inside = voxel_keys(pts, self.config.voxel_size)
        if not inside.all():
            pts, conf = pts[inside], conf[inside]
        return keys, conf, pts

    def _commit(self, changes: list[tuple[_Keyframe | None, _Keyframe | None]], add_first: bool = False) -> None:
        """One new version: take out all old contributions (freeing emptied cells), then add the new.

        ``add_first`` reverses the order, for a change that leaves most points in their cells (a
        refined pointmap at the same pose): those cells then never empty, so they are not freed and
        re-made (which fills the hash with tombstones and rebuilds it every few updates). Changes
        that move points elsewhere take out first, so that the cells they leave are reused.
        """
        self.version += 1
        steps = ((-1, [old for old, _ in changes]), (1, [new for _, new in changes]))
        for sign, ks in steps[::-1] if add_first else steps:
            parts = [self._world(k) for k in ks if k is not None]
            if parts:
                keys, w, pts = (np.concatenate(x) for x in zip(*parts))
                self._table.accumulate(keys, w, pts, sign, self.version)
        self._forget(self.version - self.config.tombstone_versions)

    def _forget(self, upto: int) -> None:
        if upto > self._forgotten:
            self._table.forget_removals(upto)
            self._forgotten = upto

    # --- reading ------------------------------------------------------------------------------

    def _cells(self, since: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exported cells (changed after ``since``): ``(keys, points f32, conf f32)``, sorted by key."""
        t = self._table
        slots = t.live_slots()
        keep = t.w[slots] >= self.config.min_weight
        if since is not None:
            keep &= t.version[slots] > since
        slots = slots[keep]
        slots = slots[np.argsort(t.keys[slots])]
        return t.keys[slots], (t.wx[slots] / t.w[slots, None]).astype(np.float32), t.w[slots].astype(np.float32)

    def points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The fused map: ``(keys (M,) int64, points (M, 3) float32, conf (M,) float32)``."""
        return self._cells()

    def __len__(self) -> int:
        return len(self._cells()[0])

    def downsampled(self, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
        """A coarser view for display: ``(points (k, 3) f32, conf (k,) f32)`` on cells of ``voxel_size``."""
        _, pts, conf = self.points()
        if len(pts) == 0:
            return pts, conf
        return downsample(pts.astype(np.float64), conf, voxel_size)

    def delta(self, since: int) -> MapDelta:
        """Cells added/changed and removed after version ``since`` (see ``MapDelta``).

        The map serves one delta consumer (the publisher): removals it has been sent are then
        forgotten, so a later ``delta`` from an older version is ``full``.
        """
        full = since < self._forgotten
        keys, pts, conf = self._cells(None if full else since)
        t = self._table
        removed = np.zeros(0, np.int64) if full else t.removed_since(since)
        # cells below min_weight that changed are gone for the receiver too
        live = t.live_slots()
        low = live[(t.w[live] < self.config.min_weight) & (t.version[live] > since)]
        if len(low) and not full:
            removed = np.union1d(removed, t.keys[low])
        out = MapDelta(since, self.version, full, keys, pts, conf, removed)
        self._forget(self.version)
        return out

    @property
    def nbytes(self) -> int:
        """Memory held: the world map's cells plus the keyframe pointmaps."""
        return self.map_nbytes + sum(k.pts.nbytes + k.conf.nbytes + k.fused.nbytes for k in self._keyframes.values())

    @property
    def map_nbytes(self) -> int:
        """Memory of the world map alone (cells, index, removal log)."""
        return self._table.nbytes()

    def to_ply_bytes(self) -> bytes:
        """The fused map as binary little-endian PLY: ``x y z confidence`` (float32)."""
        _, pts, conf = self.points()
        return encode_ply(pts, conf)
