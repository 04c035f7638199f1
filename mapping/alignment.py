"""DUSt3R-style global alignment of N views from pairwise pointmaps (the paper's offline mode).

Inputs are pair predictions ``(i, j, PairOutput)``: view i's and view j's points in view i's
frame, in that pair's own scale (both orders may be given, as separate edges). Unknowns, as in
DUSt3R's ``PointCloudOptimizer``:

* per view: a log-depth map, a camera-to-world pose (unit quaternion + translation) and a log
  focal (principal point at the image centre unless ``K`` is given and ``optimize_focal`` off);
* per edge: a pose and a log-scale taking the pair's frame into the world; the scales are
  renormalized to a geometric mean of 1 so that the trivial shrink-everything solution is out.

The loss is the confidence-weighted distance between each view's world points (its depth
back-projected through its focal and pose) and the edge's prediction mapped by the edge pose,
``sum_e sum_{v in e} mean(w_v^e * |chi_v - sigma_e P_e X_v^e|)`` with ``w = log(conf)`` (DUSt3R's
default confidence transform). Initialisation is a maximum spanning tree over edge scores
``mean(C_i) * mean(C_j)`` chained by weighted Umeyama; then Adam (lr 0.01, cosine schedule).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree
from scipy.spatial.transform import Rotation

from .geometry import PairOutput, estimate_focal, umeyama
from .sim3 import Sim3

Edge = tuple[int, int, PairOutput]


@dataclass(frozen=True)
class AlignmentResult:
    """Poses ``T_wc`` (N, 4, 4), focals (N,), depths (N, H, W), world pointmaps (N, H, W, 3)."""

    T_wc: np.ndarray
    focals: np.ndarray
    depths: np.ndarray
    points: np.ndarray
    losses: list[float]


def _edge_score(p: PairOutput) -> float:
    return float(p.conf1.mean() * p.conf2.mean())


def spanning_tree(n_views: int, edges: list[Edge]) -> list[tuple[int, int, int]]:
    """Maximum spanning tree over the view graph: ``(edge index, placed view, new view)`` in BFS order.

    Between two views the best-scoring edge of either order represents the pair.
    """
    best: dict[tuple[int, int], tuple[float, int]] = {}
    for e, (i, j, p) in enumerate(edges):
        pair = (min(i, j), max(i, j))
        score = _edge_score(p)
        if pair not in best or score > best[pair][0]:
            best[pair] = (score, e)
    if not best:
        raise ValueError("global alignment: no edges")
    rows, cols = zip(*best)
    scores = np.array([s for s, _ in best.values()])
    # maximum spanning tree = minimum spanning tree of (max + 1 - score) > 0
    cost = csr_matrix((scores.max() + 1.0 - scores, (rows, cols)), shape=(n_views, n_views))
    tree = minimum_spanning_tree(cost)
    tree = tree + tree.T
    root = int(np.argmax(np.bincount(np.array(rows + cols), minlength=n_views)))
    order, parent = breadth_first_order(tree, root, directed=False)
    if len(order) != n_views:
        raise ValueError(f"global alignment: the view graph is not connected ({len(order)} of {n_views} views reached)")
    steps = []
    for v in order[1:]:
        u = int(parent[v])
        steps.append((best[(min(u, v), max(u, v))][1], u, int(v)))
    return steps


def _initialise(n_views: int, edges: list[Edge], min_conf: float) -> tuple[list[Sim3], list[np.ndarray]]:
    """World pointmap of each view, chained along the spanning tree, and each edge's Sim(3)."""
    world: dict[int, np.ndarray] = {}
    steps = spanning_tree(n_views, edges)
    first_e = steps[0][0]
    i0, j0, p0 = edges[first_e]
    world[i0], world[j0] = p0.pts1, p0.pts2
    for e, placed, new in steps:
        if new in world:
            continue
        i, j, p = edges[e]
        mine, other = (p.pts1, p.pts2) if i == placed else (p.pts2, p.pts1)
        conf = p.conf1 if i == placed else p.conf2
        w = np.where(conf >= min_conf, conf, 0.0).reshape(-1)
        S = umeyama(mine.reshape(-1, 3), world[placed].reshape(-1, 3), w)
        world[new] = S.apply(other)
    edge_poses = []
    for i, j, p in edges:
        src = np.concatenate([p.pts1.reshape(-1, 3), p.pts2.reshape(-1, 3)])
        dst = np.concatenate([world[i].reshape(-1, 3), world[j].reshape(-1, 3)])
        w = np.concatenate([p.conf1.reshape(-1), p.conf2.reshape(-1)])
        edge_poses.append(umeyama(src, dst, np.where(w >= min_conf, w, 0.0)))
    return edge_poses, [world[v] for v in range(n_views)]


def _quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(N, 4) quaternions ``x y z w`` (normalized here) -> (N, 3, 3)."""
    q = q / q.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], -1).reshape(q.shape[:-1] + (3, 3))


def _matrix_to_quat(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_quat()  # x y z w


def global_alignment(
    n_views: int,
    edges: list[Edge],
    K: np.ndarray | None = None,
    optimize_focal: bool = True,
    iterations: int = 300,
    lr: float = 0.01,
    min_conf: float = 1.0,
    device: str | torch.device = "cpu",
) -> AlignmentResult:
    """Jointly optimize depths, poses and focals of ``n_views`` from pairwise edges (module docstring).

    ``K`` (3x3) fixes the principal point (and the starting focal); without it the principal point
    is the image centre and the focal starts from ``geometry.estimate_focal``.
    """
    if not edges:
        raise ValueError("global alignment: no edges")
    H, W = edges[0][2].pts1.shape[:2]
    for i, j, p in edges:
        if not (0 <= i < n_views and 0 <= j < n_views and i != j):
            raise ValueError(f"global alignment: edge ({i}, {j}) does not join two of {n_views} views")
        if p.pts1.shape[:2] != (H, W) or p.pts2.shape[:2] != (H, W):
            raise ValueError(f"global alignment: edge ({i}, {j}) has views of another size than {(H, W)}")
    edge_poses, world = _initialise(n_views, edges, min_conf)

    # each view's own frame and focal from its best edge as view 1
    own: dict[int, tuple[float, PairOutput]] = {}
    for i, _, p in edges:
        if i not in own or _edge_score(p) > own[i][0]:
            own[i] = (_edge_score(p), p)
    cx, cy = ((W - 1) / 2, (H - 1) / 2) if K is None else (float(K[0, 2]), float(K[1, 2]))
    poses, depths, focals = [], [], []
    for v in range(n_views):
        if v in own:
            p = own[v][1]
            w = np.where(p.conf1 >= min_conf, p.conf1, 0.0).reshape(-1)
            S = umeyama(p.pts1.reshape(-1, 3), world[v].reshape(-1, 3), w)
            depth = S.s * p.pts1[..., 2]
            f = estimate_focal(p.pts1, (cx, cy), p.conf1) if K is None else float(K[0, 0])
        else:  # a view that is only ever view 2: its points are in another frame; start at identity
            S = Sim3.identity()
            depth = world[v][..., 2]
            f = float(K[0, 0]) if K is not None else 0.5 * W / np.tan(np.radians(30))
        poses.append(S)
        depths.append(np.clip(depth, 1e-3, None))
        focals.append(f)

    dev = torch.device(device)
    opts = dict(dtype=torch.float32, device=dev)
    log_depth = torch.tensor(np.log(np.stack(depths)), **opts).requires_grad_()
    q_view = torch.tensor(np.stack([_matrix_to_quat(S.R) for S in poses]), **opts).requires_grad_()
    t_view = torch.tensor(np.stack([S.t for S in poses]), **opts).requires_grad_()
    log_f = torch.tensor(np.log(focals), **opts).requires_grad_(optimize_focal or K is None)
    q_edge = torch.tensor(np.stack([_matrix_to_quat(S.R) for S in edge_poses]), **opts).requires_grad_()
    t_edge = torch.tensor(np.stack([S.t for S in edge_poses]), **opts).requires_grad_()
    log_s = torch.tensor(np.log([S.s for S in edge_poses]), **opts).requires_grad_()

    idx_i = torch.tensor([i for i, _, _ in edges], device=dev)
    idx_j = torch.tensor([j for _, j, _ in edges], device=dev)
    X_i = torch.tensor(np.stack([p.pts1 for _, _, p in edges]), **opts).reshape(len(edges), -1, 3)
    X_j = torch.tensor(np.stack([p.pts2 for _, _, p in edges]), **opts).reshape(len(edges), -1, 3)
    w_i = torch.tensor(np.stack([np.log(np.maximum(p.conf1, 1.0)) for _, _, p in edges]), **opts).reshape(len(edges), -1)
    w_j = torch.tensor(np.stack([np.log(np.maximum(p.conf2, 1.0)) for _, _, p in edges]), **opts).reshape(len(edges), -1)
    v, u = torch.meshgrid(torch.arange(H, **opts), torch.arange(W, **opts), indexing="ij")
    du, dv = (u - cx).reshape(-1), (v - cy).reshape(-1)

    def world_points() -> torch.Tensor:
        z = log_depth.exp().reshape(n_views, -1)
        f = log_f.exp()[:, None]
        cam = torch.stack([du * z / f, dv * z / f, z], -1)
        return cam @ _quat_to_matrix(q_view).transpose(1, 2) + t_view[:, None]

    def loss_fn() -> torch.Tensor:
        chi = world_points()
        s = (log_s - log_s.mean()).exp()[:, None, None]
        R_e = _quat_to_matrix(q_edge).transpose(1, 2)
        pred_i = s * (X_i @ R_e) + t_edge[:, None]
        pred_j = s * (X_j @ R_e) + t_edge[:, None]
        li = (w_i * (chi[idx_i] - pred_i).norm(dim=-1)).mean(-1)
        lj = (w_j * (chi[idx_j] - pred_j).norm(dim=-1)).mean(-1)
        return (li + lj).mean()

    # the edge poses were fitted at the initial scale; renormalizing the scales rescales the world
    with torch.no_grad():
        g = log_s.mean()
        log_depth -= g
        t_view /= g.exp()
        t_edge /= g.exp()
    params = [p for p in (log_depth, q_view, t_view, log_f, q_edge, t_edge, log_s) if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(iterations, 1), eta_min=lr * 1e-2)
    losses = []
    for _ in range(iterations):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))

    with torch.no_grad():
        R = _quat_to_matrix(q_view).cpu().numpy().astype(np.float64)
        T = np.tile(np.eye(4), (n_views, 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = t_view.cpu().numpy()
        pts = world_points().reshape(n_views, H, W, 3).cpu().numpy()
        return AlignmentResult(T, log_f.exp().cpu().numpy().astype(np.float64),
                               log_depth.exp().cpu().numpy(), pts, losses)
