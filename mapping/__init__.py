"""Geometry, keyframes, pose graph, motion model and fusion map (imported as ``event3r_stream.mapping``).

Takes pointmaps with confidence and gives optimized poses and a fused map; never imports the model.
"""
