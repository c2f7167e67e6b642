"""Structure from Motion and visual localisation with any descriptor, through COLMAP (pycolmap).

Data flow, each step a file in the output folder::

    images → features.h5 (DoG keypoints, descriptors under test) → database.db (COLMAP: cameras,
    images, keypoints, mutual-NN matches, verified two-view geometries) → sparse/ (the model)
    → metrics.json (the paper's SfM table; with ground truth, pose errors and recalls)

``localize`` builds its map from the ground-truth poses of the mapping images (triangulation with
fixed poses, so the map is in metres) and localises each query by 2D–3D matching and absolute-pose
RANSAC.
"""
