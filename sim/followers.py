"""Follower strands: drawn strands interpolated from the simulated guides, never simulated.

A head of hair is drawn with many more strands than it simulates (TressFX, Unreal's
groom, Frostbite): ``[hair] followers = N`` grows N follower roots around each guide
root, on the same base, and every frame moves each follower with its guide.

The rule (FOLLOWER_RULE = 1): one guide with an offset carried in the guide's frame.
The guide's root frame (root direction d, u1, u2; `Model.strand_frame_local` turned by
the base pose) is parallel-transported along the guide, segment by segment (the
rotation taking one tangent into the next, Rodrigues' formula); follower vertex i is
the guide's vertex i plus its offset in that frame, blended from the root offset (the
follower root exactly, in the base frame) to the tip offset along the strand's
parameter s = i / (n - 1). Clumping (the tip offset drawn toward the guide) and a
little per-strand noise (a seeded sideways tip offset) are folded into the tip offset
when the binding is built, so the per-frame rule has no options. Then the followers'
free vertices are pushed out of the base's collider, with the collider's own push
kernel, once: a drawn strand never enters the head.

Why one guide and not barycentric blending of three (Hsu, Wang, Wu & Yuksel 2024): a
follower that blends guides on either side of a parting or of two clumps passes between
them, through the head or across the gap; one guide's follower stays a fixed distance
from a strand that the simulation keeps out of the head, so only the curvature of the
scalp can bring it in, which the push-out takes out. It also costs one guide read per
vertex, and followers of one guide share the guide's transported frame.

Followers are grouped by guide (guide_follower_offsets), so the followers of a
partition's guides form the same partition: ``prange`` over partitions, serial inside;
a follower depends on its guide alone, so the result is the same bits for any
partition or thread count.

`FollowerBinding.to_info` / `binding_from_info` are the binding in the `info` object
(and so in a recording's metadata): what a subscriber or a replay needs to rebuild the
followers bit for bit from a float32 frame of guides (`Followers.compute`).
"""

from __future__ import annotations

import base64
import hashlib
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit, prange
from scipy.spatial import cKDTree

from sim.bases import build_base
from sim.control import quat_to_matrix
from sim.scene import SceneError, parse_scene

__all__ = [
    "FOLLOWER_RULE",
    "FOLLOWER_SPREAD",
    "FOLLOWER_VERTEX_BUDGET",
    "FollowerBinding",
    "FollowerDataError",
    "Followers",
    "bind_followers",
    "binding_from_info",
    "followers_from_info",
    "interpolate_followers",
    "read_follower_binding",
]

FOLLOWER_RULE = 1
"""Version of the per-frame rule (module docstring); a reader refuses other versions."""
FOLLOWER_VERTEX_BUDGET = 2_000_000
"""Follower vertices a scene may ask for at most (24 MB of float32 positions a frame)."""
FOLLOWER_SPREAD = 0.6
"""Follower roots lie within this share of the distance to the 4th nearest other guide
root (0.5: a disk of the guide's share of the surface; a little more, so that the guides'
disks overlap and the scalp is covered)."""
NEIGHBOURS = 4


class FollowerDataError(ValueError):
    """Follower data in an `info` object that is missing, damaged or of another rule."""


@dataclass(frozen=True, eq=False)
class FollowerBinding:
    """Each follower bound to one guide, built once with the model (static).

    F followers of S guides; follower f has its guide's vertex count. Offsets are in
    the guide's frame: components along (d, u1, u2), the rows of `guide_frame`.
    """

    per_guide: int  # followers per guide (the scene's hair.followers)
    guide: np.ndarray  # (F,) int64 guide strand of each follower, rising
    guide_follower_offsets: np.ndarray  # (S+1,) int64: guide g's followers
    root_offset: np.ndarray  # [m] (F, 3) float64 follower root - guide root, guide frame
    tip_offset: np.ndarray  # [m] (F, 3) float64 offset at the tip, guide frame
    guide_frame: np.ndarray  # (S, 3, 3) float64 rows d, u1, u2 of each guide root (base frame)
    strand_offsets: np.ndarray  # (F+1,) int64 follower vertex offsets
    partition_strand_offsets: np.ndarray  # (P+1,) int64 follower ranges (the guides')
    partition_vertex_offsets: np.ndarray  # (P+1,) int64
    vertex_inv_mass: np.ndarray  # (V_f,) model dtype: 0 at roots (the push leaves them)
    root_local: np.ndarray  # [m] (F, 3) float64 follower roots in the base frame
    version: int = FOLLOWER_RULE

    @property
    def follower_count(self) -> int:
        return len(self.guide)

    @property
    def vertex_count(self) -> int:
        return int(self.strand_offsets[-1])

    def to_info(self) -> dict[str, Any]:
        """The binding as JSON values for `info`: arrays as base64 of little-endian bytes
        (exact), with a SHA-256 digest of them that `binding_from_info` checks."""
        arrays = _info_arrays(self)
        out: dict[str, Any] = {
            "rule": self.version,
            "per_guide": self.per_guide,
            "follower_count": self.follower_count,
            "vertex_count": self.vertex_count,
        }
        out.update({k: base64.b64encode(v.tobytes()).decode("ascii") for k, v in arrays.items()})
        out["digest"] = _digest(arrays)
        return out


def _info_arrays(b: FollowerBinding) -> dict[str, np.ndarray]:
    return {
        "guide_follower_offsets": np.ascontiguousarray(b.guide_follower_offsets, dtype="<i8"),
        "root_offset": np.ascontiguousarray(b.root_offset, dtype="<f8"),
        "tip_offset": np.ascontiguousarray(b.tip_offset, dtype="<f8"),
        "guide_frame": np.ascontiguousarray(b.guide_frame, dtype="<f8"),
        "root_local": np.ascontiguousarray(b.root_local, dtype="<f8"),
    }


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        h.update(key.encode())
        h.update(arrays[key].tobytes())
    return h.hexdigest()


def _layout(
    guide_offsets: np.ndarray,
    guide_partitions: np.ndarray,
    guide_follower_offsets: np.ndarray,
    dtype: np.dtype,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(guide, strand_offsets, partition strand and vertex offsets, inv_mass) of the
    followers of guides laid out by guide_offsets (S+1) with per-guide follower ranges."""
    per = np.diff(guide_follower_offsets)
    guide = np.repeat(np.arange(len(per), dtype=np.int64), per)
    counts = np.diff(guide_offsets)[guide]
    offsets = np.zeros(len(guide) + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    pso = guide_follower_offsets[guide_partitions].astype(np.int64)
    pvo = offsets[pso].astype(np.int64)
    inv_mass = np.ones(int(offsets[-1]), dtype=dtype)
    inv_mass[offsets[:-1]] = 0.0
    return guide, offsets, pso, pvo, inv_mass


def _neighbour_distance(points: np.ndarray) -> np.ndarray:
    """(S,) distance from each point to its NEIGHBOURS-th nearest other point (the
    farthest there is where there are fewer; inf for a lone point): about twice the
    radius of the disk that holds a point's share of the surface (a disk holds NEIGHBOURS
    points at that radius), and steadier than the nearest one."""
    if len(points) < 2:
        return np.full(len(points), np.inf)
    k = min(NEIGHBOURS, len(points) - 1) + 1
    d, _ = cKDTree(points).query(points, k=k)
    return d[:, -1]


def bind_followers(
    *,
    per_guide: int,
    clump: float,
    noise: float,
    seed: int,
    strand_offsets: np.ndarray,
    partition_strand_offsets: np.ndarray,
    root_local: np.ndarray,
    root_frame: np.ndarray,
    strand_length: np.ndarray,
    snap: Any,
    dtype: np.dtype,
) -> FollowerBinding:
    """Grow `per_guide` follower roots around each guide root and bind them to it.

    Each guide's followers are drawn uniformly in the disk of radius FOLLOWER_SPREAD x the
    distance to the 4th nearest other guide root in the root's tangent plane (u1, u2), with a
    NumPy generator of `seed`, then put on the base surface by `snap` ((n, 3) base-frame
    points -> (n, 3) points on the surface; None keeps the tangent plane). Their tip
    offset is the root offset times (1 - clump) plus a sideways noise of up to `noise` [m]
    (seeded likewise).

    Args:
        per_guide: followers per guide, >= 1.
        clump: [0, 1] how far the tips draw toward the guide (1: onto it).
        noise: [m] largest sideways tip noise.
        seed: of the generator.
        strand_offsets, partition_strand_offsets: the guides' model layout.
        root_local: [m] (S, 3) guide roots, base frame.
        root_frame: (S, 3, 3) rows d, u1, u2 of the guide roots, base frame.
        strand_length: [m] (S,) guide rest lengths (a lone guide's spread is 0.1 of it).
        snap: onto the base surface, or None.
        dtype: the model dtype (of the followers' inv_mass).
    """
    S = len(root_local)
    F = S * per_guide
    rng = np.random.default_rng([int(seed), 0x466F6C6C])  # "Foll": apart from the roots'
    spacing = _neighbour_distance(root_local)
    spacing = np.where(np.isfinite(spacing), spacing, 0.1 * strand_length)
    radius = np.repeat(FOLLOWER_SPREAD * spacing, per_guide)
    guide = np.repeat(np.arange(S, dtype=np.int64), per_guide)
    r = radius * np.sqrt(rng.random(F))
    a = 2.0 * np.pi * rng.random(F)
    frame = root_frame[guide]
    roots = (
        root_local[guide]
        + (r * np.cos(a))[:, None] * frame[:, 1]
        + (r * np.sin(a))[:, None] * frame[:, 2]
    )
    if snap is not None:
        roots = np.asarray(snap(roots), dtype=np.float64)
    root_offset = np.einsum("fkj,fj->fk", frame, roots - root_local[guide])
    b = noise * np.sqrt(rng.random(F))
    c = 2.0 * np.pi * rng.random(F)
    tip_offset = root_offset * (1.0 - clump)
    tip_offset[:, 1] += b * np.cos(c)
    tip_offset[:, 2] += b * np.sin(c)
    gfo = np.arange(S + 1, dtype=np.int64) * per_guide
    _, offsets, pso, pvo, inv_mass = _layout(strand_offsets, partition_strand_offsets, gfo, dtype)
    return FollowerBinding(
        per_guide=per_guide,
        guide=guide,
        guide_follower_offsets=gfo,
        root_offset=root_offset,
        tip_offset=tip_offset,
        guide_frame=np.ascontiguousarray(root_frame, dtype=np.float64),
        strand_offsets=offsets,
        partition_strand_offsets=pso,
        partition_vertex_offsets=pvo,
        vertex_inv_mass=inv_mass,
        root_local=roots,
    )


def check_follower_budget(per_guide: int, strand_offsets: np.ndarray) -> None:
    """Refuse a follower count whose vertices exceed FOLLOWER_VERTEX_BUDGET, with the
    numbers and the largest count that fits."""
    if per_guide <= 0:
        return
    guide_vertices = int(strand_offsets[-1])
    total = per_guide * guide_vertices
    if total > FOLLOWER_VERTEX_BUDGET:
        fits = FOLLOWER_VERTEX_BUDGET // max(guide_vertices, 1)
        raise SceneError(
            f"hair.followers: {per_guide} followers per guide x {len(strand_offsets) - 1} "
            f"guides ({guide_vertices} guide vertices) = {total:,} follower vertices, over "
            f"the budget of {FOLLOWER_VERTEX_BUDGET:,}; at most {fits} per guide here"
        )


def binding_from_info(
    info: dict[str, Any], *, guide_offsets: np.ndarray, partition_strand_offsets: np.ndarray
) -> FollowerBinding:
    """The binding in an `info` object's "followers" (`FollowerBinding.to_info`) for the
    guides laid out by `guide_offsets` (S+1) in `partition_strand_offsets` (P+1).

    Raises:
        FollowerDataError: missing, of another rule, damaged (digest or sizes), or for
            another guide layout; the message says which.
    """
    data = info.get("followers")
    if not isinstance(data, dict):
        raise FollowerDataError("info has no follower data ('followers')")
    if data.get("rule") != FOLLOWER_RULE:
        raise FollowerDataError(
            f"follower rule {data.get('rule')!r}, this reader knows rule {FOLLOWER_RULE}"
        )
    kinds = {
        "guide_follower_offsets": ("<i8", ()),
        "root_offset": ("<f8", (3,)),
        "tip_offset": ("<f8", (3,)),
        "guide_frame": ("<f8", (3, 3)),
        "root_local": ("<f8", (3,)),
    }
    arrays: dict[str, np.ndarray] = {}
    for key, (dt, tail) in kinds.items():
        text = data.get(key)
        if not isinstance(text, str):
            raise FollowerDataError(f"follower data: {key!r} missing")
        try:
            raw = base64.b64decode(text.encode("ascii"), validate=True)
        except (ValueError, UnicodeEncodeError) as exc:
            raise FollowerDataError(f"follower data: {key!r} is not base64 ({exc})") from exc
        size = np.dtype(dt).itemsize * int(np.prod(tail, dtype=np.int64))
        if len(raw) % size:
            raise FollowerDataError(f"follower data: {key!r} has {len(raw)} bytes")
        arrays[key] = np.frombuffer(raw, dtype=dt).reshape((-1, *tail)).copy()
    if _digest(arrays) != data.get("digest"):
        raise FollowerDataError("follower data damaged: its digest does not match")
    S = len(guide_offsets) - 1
    gfo = arrays["guide_follower_offsets"]
    F = len(arrays["root_offset"])
    if (
        len(gfo) != S + 1 or gfo[0] != 0 or gfo[-1] != F or np.any(np.diff(gfo) < 0)
        or len(arrays["guide_frame"]) != S or len(arrays["tip_offset"]) != F
        or len(arrays["root_local"]) != F
    ):  # fmt: skip
        raise FollowerDataError(
            f"follower data is for another layout ({len(gfo) - 1} guides, {F} followers; "
            f"the frames have {S} guides)"
        )
    per = np.diff(gfo)
    guide, offsets, pso, pvo, inv_mass = _layout(
        np.asarray(guide_offsets, dtype=np.int64),
        np.asarray(partition_strand_offsets, dtype=np.int64), gfo, np.dtype(np.float32),
    )  # fmt: skip
    return FollowerBinding(
        per_guide=int(data.get("per_guide", int(per.max()) if S else 0)),
        guide=guide,
        guide_follower_offsets=gfo,
        root_offset=arrays["root_offset"],
        tip_offset=arrays["tip_offset"],
        guide_frame=arrays["guide_frame"],
        strand_offsets=offsets,
        partition_strand_offsets=pso,
        partition_vertex_offsets=pvo,
        vertex_inv_mass=inv_mass,
        root_local=arrays["root_local"],
    )


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def interpolate_followers(
    guide_pos: np.ndarray, guide_offsets: np.ndarray, partition_strand_offsets: np.ndarray,
    guide_frame: np.ndarray, base_rot: np.ndarray, guide_follower_offsets: np.ndarray,
    follower_offsets: np.ndarray, root_offset: np.ndarray, tip_offset: np.ndarray,
    scratch: np.ndarray, out_pos: np.ndarray,
) -> None:  # fmt: skip  # outputs: scratch, out_pos
    """Follower positions from their guides (FOLLOWER_RULE 1, module docstring).

    Args:
        guide_pos: [m] (V, 3) guide vertices, world frame.
        guide_offsets: (S+1,) int64 guide vertex offsets.
        partition_strand_offsets: (P+1,) int64 guide ranges per partition.
        guide_frame: (S, 3, 3) float64 rows d, u1, u2 of each guide root, base frame.
        base_rot: (3, 3) float64 world-from-base rotation.
        guide_follower_offsets: (S+1,) int64 follower range of each guide.
        follower_offsets: (F+1,) int64 follower vertex offsets.
        root_offset, tip_offset: [m] (F, 3) float64 offsets along (d, u1, u2).
        scratch: (P, n_max, 12) float64, outputs: each partition's last guide, vertex by
            vertex: its position and transported d, u1, u2.
        out_pos: [m] (V_f, 3) outputs, follower vertices, world frame.
    """
    for p in prange(partition_strand_offsets.shape[0] - 1):
        fr = scratch[p]
        for g in range(partition_strand_offsets[p], partition_strand_offsets[p + 1]):
            f0 = guide_follower_offsets[g]
            f1 = guide_follower_offsets[g + 1]
            if f0 == f1:
                continue
            a = guide_offsets[g]
            n = guide_offsets[g + 1] - a
            # the root frame in the world: d, u1, u2 = R @ rows of guide_frame[g]
            d0 = d1 = d2 = 0.0
            v0 = v1 = v2 = 0.0
            w0 = w1 = w2 = 0.0
            for k in range(3):
                d0 += base_rot[0, k] * guide_frame[g, 0, k]
                d1 += base_rot[1, k] * guide_frame[g, 0, k]
                d2 += base_rot[2, k] * guide_frame[g, 0, k]
                v0 += base_rot[0, k] * guide_frame[g, 1, k]
                v1 += base_rot[1, k] * guide_frame[g, 1, k]
                v2 += base_rot[2, k] * guide_frame[g, 1, k]
                w0 += base_rot[0, k] * guide_frame[g, 2, k]
                w1 += base_rot[1, k] * guide_frame[g, 2, k]
                w2 += base_rot[2, k] * guide_frame[g, 2, k]
            # two passes, so that the frame's chain along the strand is a few products per
            # vertex: first the positions and unit tangents (d of vertex i >= 1 is the
            # tangent of segment i - 1; a zero-length segment keeps the last one) ...
            for i in range(n):
                fr[i, 0] = np.float64(guide_pos[a + i, 0])
                fr[i, 1] = np.float64(guide_pos[a + i, 1])
                fr[i, 2] = np.float64(guide_pos[a + i, 2])
            fr[0, 3], fr[0, 4], fr[0, 5] = d0, d1, d2
            for i in range(1, n):
                t0 = fr[i, 0] - fr[i - 1, 0]
                t1 = fr[i, 1] - fr[i - 1, 1]
                t2 = fr[i, 2] - fr[i - 1, 2]
                ln2 = t0 * t0 + t1 * t1 + t2 * t2
                if ln2 > 0.0:
                    inv_ln = 1.0 / np.sqrt(ln2)
                    fr[i, 3], fr[i, 4], fr[i, 5] = t0 * inv_ln, t1 * inv_ln, t2 * inv_ln
                else:
                    fr[i, 3], fr[i, 4], fr[i, 5] = fr[i - 1, 3], fr[i - 1, 4], fr[i - 1, 5]
            # ... then u1, u2 carried from each tangent to the next: Rodrigues' rotation
            # about k = d x t (|k| = sin, c = cos), v' = c v + k x v + k (k.v) / (1 + c)
            fr[0, 6], fr[0, 7], fr[0, 8] = v0, v1, v2
            fr[0, 9], fr[0, 10], fr[0, 11] = w0, w1, w2
            for i in range(1, n):
                d0, d1, d2 = fr[i - 1, 3], fr[i - 1, 4], fr[i - 1, 5]
                t0, t1, t2 = fr[i, 3], fr[i, 4], fr[i, 5]
                c = d0 * t0 + d1 * t1 + d2 * t2
                if c > -0.999999:
                    k0 = d1 * t2 - d2 * t1
                    k1 = d2 * t0 - d0 * t2
                    k2 = d0 * t1 - d1 * t0
                    q = 1.0 / (1.0 + c)
                    kv = k0 * v0 + k1 * v1 + k2 * v2
                    e0 = v0 * c + (k1 * v2 - k2 * v1) + k0 * kv * q
                    e1 = v1 * c + (k2 * v0 - k0 * v2) + k1 * kv * q
                    e2 = v2 * c + (k0 * v1 - k1 * v0) + k2 * kv * q
                    kw = k0 * w0 + k1 * w1 + k2 * w2
                    h0 = w0 * c + (k1 * w2 - k2 * w1) + k0 * kw * q
                    h1 = w1 * c + (k2 * w0 - k0 * w2) + k1 * kw * q
                    h2 = w2 * c + (k0 * w1 - k1 * w0) + k2 * kw * q
                    v0, v1, v2, w0, w1, w2 = e0, e1, e2, h0, h1, h2
                else:  # a reversal: half a turn about u2
                    v0, v1, v2 = -v0, -v1, -v2
                fr[i, 6], fr[i, 7], fr[i, 8] = v0, v1, v2
                fr[i, 9], fr[i, 10], fr[i, 11] = w0, w1, w2
            inv = 1.0 / (n - 1) if n > 1 else 0.0
            for f in range(f0, f1):
                r0, r1, r2 = root_offset[f, 0], root_offset[f, 1], root_offset[f, 2]
                s0 = tip_offset[f, 0] - r0
                s1 = tip_offset[f, 1] - r1
                s2 = tip_offset[f, 2] - r2
                b = follower_offsets[f]
                for i in range(n):
                    s = i * inv
                    o0 = r0 + s * s0
                    o1 = r1 + s * s1
                    o2 = r2 + s * s2
                    out_pos[b + i, 0] = fr[i, 0] + o0 * fr[i, 3] + o1 * fr[i, 6] + o2 * fr[i, 9]
                    out_pos[b + i, 1] = fr[i, 1] + o0 * fr[i, 4] + o1 * fr[i, 7] + o2 * fr[i, 10]
                    out_pos[b + i, 2] = fr[i, 2] + o0 * fr[i, 5] + o1 * fr[i, 8] + o2 * fr[i, 11]


class Followers:
    """A binding, the collider its followers are pushed out of, and their positions.

    `compute` is the follower stage of a frame (after collisions and lengths, before
    splines): the same call in the simulation, a subscriber and a replay, so all three
    get the same bits from the same float32 guides. It allocates nothing.
    """

    def __init__(
        self,
        binding: FollowerBinding,
        guide_offsets: np.ndarray,
        guide_partitions: np.ndarray,
        collider: Any,
        dtype: np.dtype,
    ) -> None:
        self.binding = binding
        self.guide_offsets = np.asarray(guide_offsets, dtype=np.int64)
        self.guide_partitions = np.asarray(guide_partitions, dtype=np.int64)
        self.collider = collider
        self.positions = np.zeros((binding.vertex_count, 3), dtype=dtype)  # [m] world
        self.inv_mass = binding.vertex_inv_mass.astype(dtype)
        P = len(binding.partition_vertex_offsets) - 1
        n_max = int(np.max(np.diff(self.guide_offsets))) if len(self.guide_offsets) > 1 else 0
        self._scratch = np.zeros((P, n_max, 12))
        self.push_depth = np.zeros(P)  # [m] largest push of the last compute, per partition
        self.push_count = np.zeros(P, dtype=np.int64)

    def compute(
        self, guide_pos: np.ndarray, base_pos: np.ndarray, base_quat: np.ndarray
    ) -> np.ndarray:
        """Follower positions [m] (V_f, 3), world frame, of guides at `guide_pos` (V, 3)
        with the base at (`base_pos` [m], `base_quat` w, x, y, z); the array is reused.
        `interpolate`, then `push_out`."""
        R = quat_to_matrix(np.asarray(base_quat, dtype=np.float64))
        self.interpolate(guide_pos, R)
        self.push_out(R, np.asarray(base_pos, dtype=np.float64))
        return self.positions

    def interpolate(self, guide_pos: np.ndarray, base_rot: np.ndarray) -> None:
        """The followers from the guides (`interpolate_followers`) into `positions`."""
        b = self.binding
        interpolate_followers(
            guide_pos, self.guide_offsets, self.guide_partitions, b.guide_frame, base_rot,
            b.guide_follower_offsets, b.strand_offsets, b.root_offset, b.tip_offset,
            self._scratch, self.positions,
        )  # fmt: skip

    def push_out(self, base_rot: np.ndarray, base_pos: np.ndarray) -> None:
        """`positions` out of the collider: its own push, once, on every free vertex."""
        if self.collider is None:
            return
        self.collider.collide(
            self.positions, self.inv_mass, self.binding.partition_vertex_offsets, base_rot,
            base_pos, self.push_depth, self.push_count,
        )  # fmt: skip


def _asks_for_followers(info: dict[str, Any]) -> bool:
    """Whether the info's scene draws followers (its binding may still be missing)."""
    drawn, guides = info.get("drawn_strands"), info.get("guides")
    if isinstance(drawn, int) and isinstance(guides, int):
        return drawn > guides  # the effective count (an edit may differ from the text)
    hair = info.get("scene", {}).get("hair", {}) if isinstance(info.get("scene"), dict) else {}
    count = hair.get("followers", 0) if isinstance(hair, dict) else 0
    return isinstance(count, int) and count > 0


def read_follower_binding(info: dict[str, Any]) -> tuple[FollowerBinding | None, str | None]:
    """The follower binding of an `info` object (a live service's or a recording's):
    (binding, None); (None, None) where the scene has no followers; (None, why) where
    its follower data is missing or damaged, so the guides are drawn alone."""
    if "followers" not in info and not _asks_for_followers(info):
        return None, None
    try:
        offsets = np.asarray(info["strand_offsets"], dtype=np.int64)
        parts = info.get("partition_strand_offsets") or [0, len(offsets) - 1]
        binding = binding_from_info(
            info, guide_offsets=offsets, partition_strand_offsets=np.asarray(parts, np.int64)
        )
    except (FollowerDataError, KeyError, TypeError, ValueError) as exc:
        return None, f"{exc}: the guides are drawn alone, without their followers"
    return binding, None


# the collider of the last scene a subscriber rebuilt followers for (a mesh's BSP takes
# seconds to build; an info change of the same scene keeps it)
_COLLIDERS: dict[tuple[str, str], Any] = {}


def followers_from_info(info: dict[str, Any]) -> tuple[Followers | None, str | None]:
    """What a subscriber or a replay needs to rebuild the followers bit for bit from a
    float32 frame of guides (`Followers.compute(frame.positions, frame.base_pos,
    frame.base_quat)`): the binding of `info` and the collider of its scene (scene_text,
    relative paths from scene_source). (followers, None); (None, None) without
    followers; (None, why) where the follower data is missing or damaged or the
    collider cannot be rebuilt: the guides are drawn alone."""
    binding, why = read_follower_binding(info)
    if binding is None:
        return None, why
    text = info.get("scene_text")
    source = info.get("scene_source")
    if not isinstance(text, str) or not text:
        return None, "the info has no scene_text to rebuild the collider: the guides alone"
    key = (text, source if isinstance(source, str) else "")
    if key not in _COLLIDERS:
        try:
            path = Path(source) if isinstance(source, str) else None
            spec = parse_scene(tomllib.loads(text), source=path, text=text)
            collider = build_base(spec.base, spec.hair).collider
        except (SceneError, OSError, tomllib.TOMLDecodeError) as exc:
            return None, f"the scene's collider cannot be rebuilt ({exc}): the guides alone"
        _COLLIDERS.clear()
        _COLLIDERS[key] = collider
    offsets = np.asarray(info["strand_offsets"], dtype=np.int64)
    parts = np.asarray(info.get("partition_strand_offsets") or [0, len(offsets) - 1], np.int64)
    followers = Followers(binding, offsets, parts, _COLLIDERS[key], np.dtype(np.float32))
    return followers, None
