"""Geometry, keyframes, pose graph, motion model and fusion map (imported as ``event3r_stream.mapping``).

Takes pointmaps with confidence and gives optimized poses and a fused map; never imports the model.
All inputs are numpy arrays: a pair prediction in one order is a ``PairOutput(pts1, conf1, pts2,
conf2)`` (``(H, W, 3)`` / ``(H, W)``, view 1's and view 2's points in view 1's frame).

Conventions (``sim3``): ``Sim3(R, t, s)`` maps ``p -> s R p + t``; ``S_ab`` maps frame b into
frame a. A keyframe pose ``S_wk`` maps the keyframe's stored pointmap into the world; outside the
package it is exchanged as the camera-to-world ``T_wc = S.T_wc`` plus ``scale = S.s``.

Modules: ``geometry`` (Umeyama, focal, depth <-> pointmap, pair -> ``RelativePose``),
``posegraph`` (gtsam ISAM2 over ``Similarity3``), ``motion`` (filterpy Kalman filter),
``keyframes`` (policy, covisibility), ``loop_closure`` (retrieval + verification), ``fusion``
(voxel-hash map, deltas, PLY bytes), ``alignment`` (DUSt3R global alignment, offline),
``trajectory`` (TUM rows), ``synthetic`` (scenes with known truth for tests and benchmarks).

Per window, a streaming runner does (``kf`` the current keyframe, ``stored[kf]`` its pointmap as
kept in ``fmap``; ``ab`` = model(keyframe, window), ``ba`` = model(window, keyframe))::

    rel = geometry.keyframe_relative(ab, ba, pts_a=stored[kf])  # S_{kf,window}, sigmas, quality
    S_ww = graph.pose(kf) @ rel.S                                # the window in the world
    motion.predict(t)
    gate = motion.update(S_ww.T_wc, position_sigma, rotation_sigma)  # Mahalanobis gate
    if gate.lost: relocalize with loops.relocalize(descriptor, verify) and motion.reset(t, T_wc)
    elif gate.accepted:
        new, why = policy.decide(rel, geometry.overlap_fraction(ab.pts2, ab.conf2, K, (W, H)))
        if new:                              # the window becomes keyframe n, stored as ba.pts1
            graph.add_keyframe(n, S_ww)
            for other in covis.add(n):       # kf and the keyframes before it
                graph.add_between(other, n, rel if other == kf else
                                  geometry.keyframe_relative(*model(other, n), stored[other], ba.pts1))
            for c in loops.detect(n, descriptor, verify):   # robust factors
                graph.add_loop(n, c.match, c.relative); covis.link(n, c.match)
            moved = graph.update()           # ISAM2 (+ iterations after a loop closure)
            graph.reject_inconsistent_loops()
            fmap.add_keyframe(n, ba.pts1, ba.conf1, graph.pose(n))
            fmap.set_poses({k: graph.pose(k) for k in moved})  # re-fuses only what moved
        else:                                # refine the keyframe's pointmap (MASt3R-SLAM)
            s = geometry.scale_between(ab.pts1, stored[kf])
            fmap.update_keyframe(kf, s * ab.pts1, ab.conf1)
    publish(fmap.delta(last_version))        # cells added/changed/removed since then

``verify(candidate)`` returns ``geometry.keyframe_relative(*model(n, candidate), stored[n],
stored[candidate])`` (or ``None``). ``tests/test_mapping_pipeline.py`` runs exactly this loop on a
simulated camera. Offline, ``alignment.global_alignment`` refines N views jointly.
"""

from __future__ import annotations

import re
from importlib import metadata

GTSAM_MINIMUM = (4, 3)  # Similarity3 values and factors (4.2 refuses them)


def check_gtsam_version(installed: str) -> None:
    """Raise ImportError naming the version needed when ``installed`` is older than 4.3."""
    numbers = tuple(int(n) for n in re.findall(r"\d+", installed)[:2])
    if numbers < GTSAM_MINIMUM:
        need = ".".join(map(str, GTSAM_MINIMUM))
        raise ImportError(f"event3r-stream needs gtsam >= {need} (Similarity3 factors); gtsam {installed} is "
                          f"installed: pip install 'gtsam>={need}'")


try:
    check_gtsam_version(metadata.version("gtsam"))
except metadata.PackageNotFoundError:  # a build from source, without package metadata: trust it
    pass

