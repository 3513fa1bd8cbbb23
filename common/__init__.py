"""The bottom layer: simulator-free helpers that envs, encoders, world models and agents share.

``camera_geometry`` (the one camera convention's maths), ``voxel`` (point cloud -> voxel grid), ``normalizer`` (the
min-max normaliser fitted on demos), ``lazy_exports`` (PEP 562 package exports) and ``figures`` (saving a
matplotlib figure). Each needs only torch / numpy (matplotlib for figures) and imports nothing else of rl4d, so a
layer above may use it without pulling in the simulators (``tests/test_layering.py`` checks the direction).
"""
