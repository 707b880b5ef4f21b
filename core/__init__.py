"""scanloc core: localize a photo directly in a dense coloured point cloud.

The method of Nadeem et al., "Unconstrained Matching of 2D and 3D Descriptors for
6-DOF Pose Estimation": SIFT on images, 3D keypoints + RIFT on the cloud, a learned
two-stage Descriptor-Matcher, MLESAC + P3P and refinement. Grouped by stage:

- io/: scene directories (scenes), dataset importers (importers/), stored maps (mapio)
- features/: 2D SIFT (features2d); 3D keypoints and RIFT (features3d, scalespace, rift,
  pointcloud)
- matching/: 2D-3D training pairs (trainingset), the Descriptor-Matcher (matcher, trees,
  treekernels), the fast preset's shortlist (candidates)
- pose/: MLESAC + P3P (mlesac) and the pose stage with refinement (estimate)
- the pipeline at the top: localize (query), mapbuild (map building), evaluate, presets,
  config, cli; shared helpers geometry, metrics, errors; synthetic (the demo scene writer)
"""

__version__ = "0.1.0"
