"""The fast preset's candidate stage: a shortlist of 3D keypoints per query keypoint, so the
Descriptor-Matcher scores a few pairs per 2D keypoint instead of all N3.

The index holds the training images' SIFT descriptors that the training set attached to each
3D keypoint (its positives), all of them or at most ``max_per_keypoint`` per keypoint (a
random subset); a query descriptor's
``k`` nearest neighbours (faiss HNSW, or exact search) name the candidate 3D keypoints. The
Descriptor-Matcher still decides which candidates match.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.config import merge_config
from core.errors import InvalidInputError, MapFormatError
from core.matching.defaults import CANDIDATES as DEFAULT_CONFIG
from core.matching.trainingset import first_n_per_group


@dataclass(frozen=True)
class CandidateIndex:
    """``desc`` (M, 128) float32 training descriptors, ``kp3d`` (M,) their 3D keypoints."""

    desc: np.ndarray
    kp3d: np.ndarray
    config: dict[str, Any]
    index: Any  # faiss index over desc

    @classmethod
    def build(cls, pos_desc2d: np.ndarray, pos_kp3d: np.ndarray,
              config: Mapping[str, Any] | None = None) -> CandidateIndex:
        cfg = merge_config(DEFAULT_CONFIG, config, "candidates")
        if len(pos_desc2d) == 0:
            raise InvalidInputError("no training descriptors to index")
        cap = int(cfg["max_per_keypoint"])
        if cap < 0:
            raise InvalidInputError("candidates.max_per_keypoint must be >= 0 (0 = all)")
        if cap == 0:
            keep = np.arange(len(pos_kp3d))
        else:
            rng = np.random.default_rng(int(cfg["seed"]))
            order = rng.permutation(len(pos_kp3d))
            kp = pos_kp3d[order]
            srt = np.argsort(kp, kind="stable")
            keep = np.sort(order[srt[first_n_per_group(kp[srt], cap)]])
        desc = np.ascontiguousarray(pos_desc2d[keep], np.float32)
        return cls(desc, pos_kp3d[keep].astype(np.int64), cfg, _make_index(desc, cfg))

    def arrays(self) -> dict[str, np.ndarray]:
        import faiss

        # the index stores the vectors itself (flat storage): they are not written twice
        return {"cand_kp3d": self.kp3d, "cand_index": faiss.serialize_index(self.index)}

    @classmethod
    def from_arrays(cls, a: Mapping[str, np.ndarray], config: Mapping[str, Any]) -> CandidateIndex:
        import faiss

        cfg = merge_config(DEFAULT_CONFIG, config, "candidates")
        try:
            kp = a["cand_kp3d"].astype(np.int64)
            index: Any = faiss.deserialize_index(np.ascontiguousarray(a["cand_index"], np.uint8))
            # maps written before 2026-12-16 store the vectors twice (cand_desc)
            desc = (a["cand_desc"].astype(np.float32) if "cand_desc" in a
                    else _stored_vectors(index))
        except (KeyError, RuntimeError) as e:
            raise MapFormatError(f"candidate index is missing or corrupt: {e}") from e
        if index.ntotal != len(desc) or len(kp) != len(desc):
            raise MapFormatError("candidate index does not match its descriptors")
        if hasattr(index, "hnsw"):  # the stored index decides, whatever the config says
            index.hnsw.efSearch = int(cfg["ef_search"])
        return cls(desc, kp, cfg, index)

    def search(self, query: np.ndarray, k: int | None = None, ef_search: int | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """Candidate pairs (i2, i3), unique, for query descriptors (N2, 128): the 3D keypoints
        of each query descriptor's ``k`` nearest training descriptors."""
        import faiss

        k = int(k or self.config["k"])
        params = None
        if hasattr(self.index, "hnsw"):  # per call: no shared state between concurrent queries
            ef = max(int(ef_search or self.config["ef_search"]), k)
            params = faiss.SearchParametersHNSW(efSearch=ef)  # type: ignore[call-arg]
        if len(query) == 0:
            e = np.zeros(0, np.int64)
            return e, e
        _, nn = self.index.search(np.ascontiguousarray(query, np.float32), k, params=params)
        i2 = np.repeat(np.arange(len(query)), k)
        flat = nn.reshape(-1)
        ok = flat >= 0
        i2, i3 = i2[ok], self.kp3d[flat[ok]]
        n3 = int(self.kp3d.max()) + 1
        key = np.unique(i2 * n3 + i3)
        return key // n3, key % n3


def _stored_vectors(index: Any) -> np.ndarray:
    """A copy (ntotal, d) float32 of the vectors a flat or HNSW-flat faiss index stores."""
    import faiss

    storage = faiss.downcast_index(index.storage) if hasattr(index, "hnsw") else index
    if not hasattr(storage, "get_xb"):
        raise RuntimeError(f"unsupported index storage {type(storage).__name__}")
    n, d = int(index.ntotal), int(index.d)
    return faiss.rev_swig_ptr(storage.get_xb(), n * d).reshape(n, d).copy()


def _make_index(desc: np.ndarray, cfg: Mapping[str, Any]) -> Any:
    import faiss

    d = desc.shape[1]
    index: Any
    if cfg["index"] == "flat":
        index = faiss.IndexFlatL2(d)
    elif cfg["index"] == "hnsw":
        index = faiss.IndexHNSWFlat(d, int(cfg["hnsw_m"]))
        index.hnsw.efConstruction = int(cfg["ef_construction"])
        index.hnsw.efSearch = int(cfg["ef_search"])
    else:
        raise InvalidInputError(f"candidates.index must be 'hnsw' or 'flat', got {cfg['index']}")
    # HNSW insertion on several OpenMP threads links the graph in the order the threads happen
    # to reach each node: not reproducible. One thread (for this calling thread only: the
    # OpenMP thread count is a per-thread setting, concurrent searches keep theirs), so that
    # a map is the same bit for bit on every build (core.parallel).
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        index.add(desc)
    finally:
        faiss.omp_set_num_threads(threads)
    return index
