"""The feature stages' documented default options: 2D SIFT (core.features.features2d) and
3D keypoints + RIFT (core.features.features3d); plain data, so the presets import no
OpenCV or scipy.
"""

from typing import Any

# core.features.features2d
FEATURES2D: dict[str, Any] = {
    "max_keypoints": 2000,        # strongest SIFT responses kept per image (0 = all)
    "root_sift": False,           # RootSIFT (Arandjelovic & Zisserman 2012) instead of SIFT
    "contrast_threshold": 0.02,   # OpenCV SIFT contrastThreshold (lower -> more keypoints)
    "edge_threshold": 10.0,       # OpenCV SIFT edgeThreshold
    "n_octave_layers": 3,
    "sigma": 1.6,
}


# core.features.features3d
FEATURES3D: dict[str, Any] = {
    "detector": "sift3d",        # "sift3d" (DoG on colour/curvature) or "harris3d" (geometry)
    "voxel_size": 0.01,          # m; input is voxel-averaged to this before everything
    "normal_radius": 0.03,       # m; PCA radius for normals/curvature (<= 30 nearest points)
    "sift3d": {
        "min_scale": 0.01,       # m; sigma of the first detected scale (>= voxel_size)
        "n_octaves": 3,          # octave o has base sigma min_scale * 2**o
        "n_scales_per_octave": 3,
        "min_contrast": 0.005,   # min |DoG| of intensity (intensity in [0, 1])
        "min_contrast_curvature": 0.005,  # min |DoG| of surface variation (in [0, 1/3])
        "edge_ratio": 10.0,      # max principal-curvature ratio of the DoG (as Lowe); 0 = off
        "max_border_offset": 0.8,  # drop extrema whose Gaussian-weighted neighbourhood centroid
                                   # is > this * sigma off in the tangent plane: a straight
                                   # border gives 0.72, a corner 1.0; 0.5 also drops points
                                   # less than ~sigma / 2 inside a border; >= 2 = off
        "channel": "intensity",  # "intensity", "curvature" or "both" (union)
    },
    "harris3d": {
        "radius": 0.04,          # m; neighbourhood of the normal covariance
        "threshold": 1e-3,       # min response (det of the mean n n^T, at most 1/27)
        "nms_radius": 0.03,      # m; a keypoint is the largest response within this radius
    },
    "rift": {
        "radius": 0.08,          # m; support radius
        "n_rings": 4,            # distance bins
        "n_bins": 8,             # gradient-orientation bins over [0, pi] (wrapping, as PCL)
        "gradient_radius": 0.03,  # m; intensity-gradient fit radius (<= 30 nearest points)
    },
    "max_keypoints": 30000,      # strongest kept (0 = all)
    "tile_m": None,              # m; None = whole cloud at once; else cubic tiles of this edge
                                 # with a margin (core.features.tiles): same keypoints and
                                 # descriptors, memory bounded by the tile
}
