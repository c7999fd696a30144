"""Physics-made bins: identical parts (and other objects) dropped into a bin with pybullet until they rest.

A mesh's plain convex hull makes interlocking parts (brackets, clips) slide over each other and
jitter forever, so each part gets a V-HACD convex decomposition, computed once and cached on disk
under a hash of the mesh.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from activepose.config import check_fields
from activepose.errors import InputError

from ..cache import cache_dir
from ..geometry.so3 import random_rotation

__all__ = ["BinSpec", "Pile", "bin_mesh", "convex_decomposition", "drop_parts", "drop_pile"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BinSpec:
    """An open box standing on the world floor, centred on the world origin (z up), metres."""

    size_x: float = 0.30
    """Inner length along world x."""
    size_y: float = 0.22
    """Inner width along world y."""
    height: float = 0.10
    """Wall height above the floor (z = 0 is the floor's top surface)."""
    wall: float = 0.01
    """Wall and floor thickness."""

    def __post_init__(self):
        check_fields(self, size_x="positive", size_y="positive", height="positive", wall="positive")


@dataclass(frozen=True)
class Pile:
    """Resting poses of what :func:`drop_pile` dropped and kept (inside the bin)."""

    T_w_o: np.ndarray
    """(M, 4, 4) poses of the M parts kept, metres."""
    T_w_d: np.ndarray
    """(D, 4, 4) poses of the D distractor objects kept, metres."""
    distractor_index: np.ndarray
    """(D,) int index of each kept distractor in the ``distractors`` given to :func:`drop_pile`."""


def bin_mesh(spec: BinSpec) -> trimesh.Trimesh:
    """Render mesh of the bin (floor and four walls) in the world frame."""
    t, h = spec.wall, spec.height
    ox, oy = spec.size_x / 2 + t, spec.size_y / 2 + t
    boxes = [
        ((2 * ox, 2 * oy, t), (0, 0, -t / 2)),
        ((t, 2 * oy, h), (ox - t / 2, 0, h / 2)),
        ((t, 2 * oy, h), (-ox + t / 2, 0, h / 2)),
        ((2 * ox - 2 * t, t, h), (0, oy - t / 2, h / 2)),
        ((2 * ox - 2 * t, t, h), (0, -oy + t / 2, h / 2)),
    ]
    parts = []
    for ext, c in boxes:
        b = trimesh.creation.box(ext)
        b.apply_translation(c)
        parts.append(b)
    return trimesh.util.concatenate(parts)


@contextlib.contextmanager
def _silence_stdout():
    """V-HACD prints its progress from C straight to file descriptor 1; hide it."""
    try:
        fd = os.dup(1)
    except OSError:  # pragma: no cover - no stdout at all
        yield
        return
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(fd, 1)
            os.close(fd)


def convex_decomposition(mesh: trimesh.Trimesh, resolution: int = 50_000, max_hulls_vertices: int = 32,
                         concavity: float = 0.01, depth: int = 8) -> Path:
    """Path to a cached V-HACD decomposition (OBJ, one object per convex piece) of ``mesh`` (metres).

    The defaults keep pieces few (a T fitting: 10, not 61 with V-HACD's own defaults): contact
    cost grows with the number of hull pairs, and a 61-hull part never settles in a pile.
    """
    import pybullet as p

    h = hashlib.sha1()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(f"{resolution}-{max_hulls_vertices}-{concavity}-{depth}".encode())
    out = cache_dir("vhacd") / f"{h.hexdigest()[:16]}.obj"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "in.obj"
        mesh.export(src)
        dst = Path(tmp) / "out.obj"
        cid = p.connect(p.DIRECT)
        try:
            with _silence_stdout():
                p.vhacd(str(src), str(dst), str(Path(tmp) / "log.txt"), resolution=resolution,
                        maxNumVerticesPerCH=max_hulls_vertices, concavity=concavity, depth=depth,
                        physicsClientId=cid)
        finally:
            p.disconnect(cid)
        if not dst.exists() or dst.stat().st_size == 0:
            raise RuntimeError(f"V-HACD produced no decomposition for a mesh of {len(mesh.faces)} faces")
        tmp_out = out.with_suffix(f".{os.getpid()}.tmp")
        tmp_out.write_bytes(dst.read_bytes())
        os.replace(tmp_out, out)  # atomic: parallel workers may race to build the same file
    return out


def drop_parts(mesh: trimesh.Trimesh, n: int, spec: BinSpec = BinSpec(), seed: int | np.random.Generator = 0,
               density: float = 2700.0, max_steps: int = 2400, time_step: float = 1.0 / 240.0,
               decomposition: Path | None = None) -> np.ndarray:
    """Drop ``n`` copies of ``mesh`` into the bin and let them settle (:func:`drop_pile` without distractors).

    Returns:
        T_w_o: (M, 4, 4) resting poses of the M <= n parts inside the bin, metres.
    """
    return drop_pile(mesh, n, spec, seed, density=density, max_steps=max_steps, time_step=time_step,
                     decomposition=decomposition).T_w_o


def drop_pile(mesh: trimesh.Trimesh, n: int, spec: BinSpec = BinSpec(), seed: int | np.random.Generator = 0,
              distractors: Sequence[trimesh.Trimesh] = (), density: float = 2700.0,
              distractor_density: float = 1000.0, max_steps: int = 2400, time_step: float = 1.0 / 240.0,
              decomposition: Path | None = None, min_wave: int = 1, settle_share: float = 1.0) -> Pile:
    """Drop ``n`` copies of ``mesh`` and the ``distractors`` (convex objects, collided as their hulls,
    each centred on its bounding box) into the bin and let them settle.

    Objects are released in waves of random positions and orientations just above the pile (the
    distractors at random places in the sequence), then simulated until ``settle_share`` of them
    move less than 0.3 mm and 0.5° in a quarter second (or ``max_steps`` pass). Objects that end up
    outside the bin are removed. ``min_wave``: fewest objects released at once; a small bin holds
    one part per wave, and waiting for each makes deep piles slow.
    """
    import pybullet as p

    if n < 1:
        raise InputError(f"need at least one part to drop, got n={n}")
    if not 0.0 < settle_share <= 1.0:
        raise InputError(f"settle_share must be in (0, 1], got {settle_share}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    decomposition = decomposition or convex_decomposition(mesh)
    cid = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setPhysicsEngineParameter(fixedTimeStep=time_step, numSolverIterations=20, physicsClientId=cid)
        t, h = spec.wall, spec.height
        ox, oy = spec.size_x / 2 + t, spec.size_y / 2 + t
        H = 3.0 * h  # physical walls are taller than rendered ones so that nothing bounces out
        walls = [
            ((ox, oy, t / 2), (0, 0, -t / 2)),
            ((t / 2, oy, H / 2), (ox - t / 2, 0, H / 2)),
            ((t / 2, oy, H / 2), (-ox + t / 2, 0, H / 2)),
            ((ox, t / 2, H / 2), (0, oy - t / 2, H / 2)),
            ((ox, t / 2, H / 2), (0, -oy + t / 2, H / 2)),
        ]
        for half, c in walls:
            cs = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
            b = p.createMultiBody(0, cs, basePosition=c, physicsClientId=cid)
            p.changeDynamics(b, -1, lateralFriction=0.6, restitution=0.05, physicsClientId=cid)

        col = p.createCollisionShape(p.GEOM_MESH, fileName=str(decomposition), physicsClientId=cid)
        volume = float(abs(mesh.volume)) if mesh.is_volume else float(mesh.convex_hull.volume)
        mass = max(density * volume, 1e-3)
        r = 0.5 * float(np.linalg.norm(mesh.extents))
        # What is dropped, in release order: (collision shape, mass, bounding radius), parts first.
        shapes = [(col, mass, r)] * n
        for d in distractors:
            hull = d.convex_hull
            cs = p.createCollisionShape(p.GEOM_MESH, vertices=np.asarray(hull.vertices).tolist(), physicsClientId=cid)
            shapes.append((cs, max(distractor_density * float(hull.volume), 1e-3),
                           0.5 * float(np.linalg.norm(hull.extents))))
        order = np.arange(len(shapes)) if not distractors else rng.permutation(len(shapes))
        # pybullet reports the pose of the inertial frame; keeping it at the mesh origin (the
        # bounding-box centre) makes reported poses the mesh poses, at a small cost in dynamics.
        bodies = []
        margin = r + 0.005
        per_wave = max(min_wave, 1, int((spec.size_x - 2 * margin) * (spec.size_y - 2 * margin) / (2.2 * r) ** 2))
        top = 0.0  # height of the pile so far
        # Parts are released in waves just above the pile, as a bin is filled in practice: a tall
        # column released at once falls far, bounces hard and takes long to come to rest.
        wave: list[tuple[np.ndarray, float]] = []  # spawn points and radii of the current wave
        for i, k in enumerate(order):
            shape, m_k, r_k = shapes[k]
            margin = r_k + 0.005
            if i and i % per_wave == 0:
                for _ in range(90):
                    p.stepSimulation(physicsClientId=cid)
                top = max(p.getBasePositionAndOrientation(b, physicsClientId=cid)[0][2] for b in bodies)
                wave = []
            # Spawn spheres must not overlap: two parts created inside each other fight the
            # penetration solver for ever and never settle.
            z = max(top, 0.0) + 1.2 * r_k + rng.uniform(0, 0.5 * r_k)
            for _ in range(100):
                pos = np.array([
                    rng.uniform(-spec.size_x / 2 + margin, spec.size_x / 2 - margin) if spec.size_x > 2 * margin else 0,
                    rng.uniform(-spec.size_y / 2 + margin, spec.size_y / 2 - margin) if spec.size_y > 2 * margin else 0,
                    z,
                ])
                if all(np.linalg.norm(pos - w) > 1.025 * (r_w + r_k) for w, r_w in wave):
                    break
            else:
                z += 2.2 * r_k
                pos[2] = z
            wave.append((pos, r_k))
            q = Rotation.from_matrix(random_rotation(rng)).as_quat()
            b = p.createMultiBody(m_k, shape, basePosition=pos.tolist(), baseOrientation=q.tolist(),
                                  physicsClientId=cid)
            # Bullet's sleeping freezes parts whose motion stays below its thresholds for a while:
            # without it, solver jitter on many-hull parts keeps a resting pile creeping for ever.
            p.changeDynamics(b, -1, lateralFriction=0.6, restitution=0.05, linearDamping=0.05,
                             angularDamping=0.05, activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING,
                             physicsClientId=cid)
            bodies.append(b)
        def _poses():
            st = [p.getBasePositionAndOrientation(b, physicsClientId=cid) for b in bodies]
            return np.array([s[0] for s in st]), np.array([s[1] for s in st])

        # Settled means the poses stop changing: contact solvers leave velocity noise on parts
        # that rest (a gear on its teeth, a T fitting's 49 hulls), so velocities never all vanish.
        # A deep pile never stops boiling everywhere at once; there most of it resting is enough.
        stat = np.max if settle_share >= 1.0 else (lambda x: np.quantile(x, settle_share))
        last_t, last_q = _poses()
        for step in range(max_steps):
            if step == 240:
                # The drop is over; heavy damping ends the slow creeping that is left without
                # changing where the parts lie.
                for b in bodies:
                    p.changeDynamics(b, -1, linearDamping=0.9, angularDamping=0.9, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            if step % 60 == 59:
                t_now, q_now = _poses()
                moved = stat(np.linalg.norm(t_now - last_t, axis=1))
                turned = stat(2 * np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", q_now, last_q)), 0, 1)))
                last_t, last_q = t_now, q_now
                if moved < 3e-4 and turned < np.radians(0.5):
                    log.debug("settled after %d steps", step + 1)
                    break
        else:  # expected of deep piles (settle_share < 1), news of a sparse one
            log.log(logging.DEBUG if settle_share < 1.0 else logging.INFO,
                    "parts still moving after %d steps; taking their poses anyway", max_steps)
        poses, kept_d, poses_d = [], [], []
        for b, k in zip(bodies, order, strict=True):
            pos, q = p.getBasePositionAndOrientation(b, physicsClientId=cid)
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat(q).as_matrix()
            T[:3, 3] = pos
            inside = abs(pos[0]) < spec.size_x / 2 and abs(pos[1]) < spec.size_y / 2 and -0.01 < pos[2] < 0.5
            if inside and k < n:
                poses.append(T)
            elif inside:
                kept_d.append(k - n)
                poses_d.append(T)
        if len(poses) < n:
            log.info("%d of %d parts left the bin and were removed", n - len(poses), n)
        # Parts keep their release order; distractors are listed in the order they were given.
        srt = np.argsort(kept_d, kind="stable")
        return Pile(T_w_o=np.array(poses).reshape(-1, 4, 4), T_w_d=np.array(poses_d).reshape(-1, 4, 4)[srt],
                    distractor_index=np.asarray(kept_d, dtype=int)[srt])
    finally:
        p.disconnect(cid)
