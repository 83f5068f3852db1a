"""Multi-view stereo on the CPU: undistorted views, view selection, plane-sweep depth maps with NCC,
geometric-consistency filtering and fusion into one coloured cloud.

Conventions: ``cam_from_world`` (R, t), x = K (R X + t), K in COLMAP's pixel convention (the top-left
pixel's centre at (0.5, 0.5)); depth is the camera-frame z in model units; ``inf`` = no depth.
"""
