"""scanloc core: localize a photo directly in a dense coloured point cloud.

The method of Nadeem et al., "Unconstrained Matching of 2D and 3D Descriptors for
6-DOF Pose Estimation": SIFT on images, 3D keypoints + RIFT on the cloud, a learned
two-stage Descriptor-Matcher, MLESAC + P3P and refinement. One module per stage:

- scenes: scene directory I/O (cloud.ply + cameras.json + images)
- importers.sevenscenes / synthetic: scene writers
- features2d / features3d: keypoints and descriptors
- trainingset: 2D-3D training pairs (back ray tracing, Depth Block Filtering)
- matcher: the Descriptor-Matcher (tree + forest), stored without pickle
- candidates: the fast preset's shortlist in front of the matcher
- pose: MLESAC + P3P and refinement
- localize / mapbuild / mapio: query, map building, stored maps
- metrics: pose errors and the paper-style summary
"""

__version__ = "0.1.0"
