"""The feature database's inverted file (``FeatureDatabase.use_index``, ``database_search: ivf``):
faiss's IVF-Flat over inner products, with an HNSW graph over the cells' centres.

The entries are split into cells of about ``cell_size`` around k-means centres, and a query reads only
its ``probes`` nearest cells, so its cost stays about the same however many entries there are
(docs/results/bench/scale.md: recall of the exact 24 nearest >= 0.98 from 1x to 64x).
"""

from __future__ import annotations

import numpy as np

__all__ = ["inverted_file", "INDEX_CELL", "INDEX_PROBES"]

#: entries a cell, cells a query reads, links of the graph over the cells' centres, k-means samples a
#: cell
INDEX_CELL = 512
INDEX_PROBES = 8
INDEX_CENTRE_LINKS = 32
INDEX_TRAIN_PER_CELL = 64


def inverted_file(keys: np.ndarray, cell_size: int = INDEX_CELL, probes: int = INDEX_PROBES,
                  threads: int = 1):
    """The faiss index of unit ``keys`` (N, D) float32, built on ``threads`` threads (one, with faiss's
    fixed seed: the same index every time); its queries then run on one thread."""
    try:
        import faiss
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise RuntimeError("database_search 'ivf' needs faiss: pip install -r requirements.txt") from exc
    keys = np.ascontiguousarray(keys, dtype=np.float32)
    dim = keys.shape[1]
    cells = max(1, len(keys) // int(cell_size))
    faiss.omp_set_num_threads(max(1, int(threads)))
    centres = faiss.IndexHNSWFlat(dim, INDEX_CENTRE_LINKS, faiss.METRIC_INNER_PRODUCT)
    index = faiss.IndexIVFFlat(centres, dim, cells, faiss.METRIC_INNER_PRODUCT)
    # k-means on evenly spaced entries, at most INDEX_TRAIN_PER_CELL a cell
    index.train(keys[:: max(1, len(keys) // (cells * INDEX_TRAIN_PER_CELL))])
    index.add(keys)
    index.nprobe = min(int(probes), cells)
    centres.hnsw.efSearch = max(64, 2 * index.nprobe)
    faiss.omp_set_num_threads(1)  # queries: one thread, as every search of the node
    return index
