"""The lifted training keypoints of a map: the guided refinement's database, built by
core.build.lift.

Stored per map (``lifted.npz``): ``xyz`` (L, 3) float64 metres, ``descriptors`` (L, 128)
uint8 (the unit-norm SIFT descriptor times 512, clipped), ``image`` (L,) int32 training view
index, and per view ``view_center`` (T, 3) metres and ``view_axis`` (T, 3) unit optical axis
in the world frame (for choosing the views near a coarse pose).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from core.errors import MapFormatError
from core.geometry import Pose

DESC_SCALE = 512.0  # unit-norm SIFT components are <= ~0.5: x 512 fits uint8 with little clipping


def quantize(desc: np.ndarray) -> np.ndarray:
    """Unit-norm float descriptors (N, D) -> uint8 (N, D)."""
    return np.clip(np.rint(np.asarray(desc, np.float32) * DESC_SCALE), 0, 255).astype(np.uint8)



@dataclass(frozen=True)
class LiftedFeatures:
    """The lifted training keypoints of a map (shapes in the module docstring)."""

    xyz: np.ndarray
    descriptors: np.ndarray
    image: np.ndarray
    view_center: np.ndarray
    view_axis: np.ndarray

    def __len__(self) -> int:
        return len(self.xyz)

    @cached_property
    def inverse_norms(self) -> np.ndarray:
        """(L,) float32 1 / L2 norm of the stored uint8 descriptors (dot products are taken
        with the uint8 values and scaled by these)."""
        d = self.descriptors.astype(np.float32)
        return (1.0 / np.maximum(np.sqrt(np.einsum("ld,ld->l", d, d)), 1e-12)).astype(np.float32)

    @cached_property
    def offsets(self) -> np.ndarray:
        """(T + 1,) start of each view's rows (rows are grouped by view, in view order)."""
        return np.searchsorted(self.image, np.arange(len(self.view_center) + 1)).astype(np.int64)

    @classmethod
    def from_views(cls, views: list[tuple[np.ndarray, np.ndarray]], poses: list[Pose]
                   ) -> LiftedFeatures:
        """From per-view ``(xyz (L_i, 3), uint8 descriptors (L_i, D))`` and the views' poses."""
        xyz = [np.asarray(x, np.float64).reshape(-1, 3) for x, _ in views]
        desc = [np.asarray(d, np.uint8) for _, d in views]
        img = [np.full(len(x), i, np.int32) for i, x in enumerate(xyz)]
        dim = desc[0].shape[1] if desc else 128
        return cls(np.concatenate(xyz) if xyz else np.zeros((0, 3)),
                   np.concatenate(desc) if desc else np.zeros((0, dim), np.uint8),
                   np.concatenate(img) if img else np.zeros(0, np.int32),
                   np.array([p.center for p in poses]).reshape(-1, 3),
                   np.array([p.R[2] for p in poses]).reshape(-1, 3))

    def arrays(self) -> dict[str, np.ndarray]:
        return {"xyz": self.xyz, "descriptors": self.descriptors, "image": self.image,
                "view_center": self.view_center, "view_axis": self.view_axis}

    @classmethod
    def from_arrays(cls, a: Mapping[str, np.ndarray]) -> LiftedFeatures:
        """Validated load of ``arrays()``; raises MapFormatError on missing or bad arrays."""
        try:
            out = cls(np.asarray(a["xyz"], np.float64), np.asarray(a["descriptors"]),
                      np.asarray(a["image"], np.int32), np.asarray(a["view_center"], np.float64),
                      np.asarray(a["view_axis"], np.float64))
        except KeyError as e:
            raise MapFormatError(f"lifted.npz lacks array {e}") from e
        n, t = len(out.xyz), len(out.view_center)
        if out.xyz.shape != (n, 3) or out.descriptors.dtype != np.uint8 \
                or out.descriptors.ndim != 2 or len(out.descriptors) != n \
                or out.image.shape != (n,) or out.view_axis.shape != (t, 3) \
                or (n and (out.image.min() < 0 or out.image.max() >= t
                           or bool(np.any(np.diff(out.image) < 0)))):
            raise MapFormatError("lifted.npz has the wrong shapes or view indices")
        return out
