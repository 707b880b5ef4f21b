"""scanloc core: localize a photo directly in a dense coloured point cloud.

The method of Nadeem et al., "Unconstrained Matching of 2D and 3D Descriptors for
6-DOF Pose Estimation": SIFT on images, 3D keypoints + RIFT on the cloud, a learned
two-stage Descriptor-Matcher, MLESAC + P3P and refinement. Grouped by purpose, each layer
importing only the layers below it (the import-linter contract in pyproject.toml):

- cli/: the ``scanloc`` command (main) and its importer commands (imports)
- eval/ and build/: scoring and pictures (evaluate, plots, visualize); the map build
  (mapbuild, its stages' lift and calibrate, presets, defaults)
- query/: one photo to a pose (localize, its config, camera, matches, result, intrinsics,
  conventions, multimap, batch)
- map/: the stored map (mapio, ids, preview)
- datasets/ and pose/: scene makers and importers (sevenscenes, tum, twelvescenes, colmap,
  e57images, rgbd, registration, reference, synthetic, realistic, site); the pose (estimate,
  mlesac, refine, selfcal, confidence, prior)
- features/ and matching/: 2D SIFT and 3D keypoints + RIFT (features2d, features3d, tiles,
  scalespace, rift, pointcloud, lifted); training pairs and the Descriptor-Matcher
  (trainingset, matcher, estimators, search, trees, binned, binnedforest, candidates)
- io/: file formats and the scene directory (clouds, scenes, exif)
- the shared kernel: errors, config, geometry, parallel, progress, metrics
"""

__version__ = "0.1.0"
