"""The feature database's inverted file (``FeatureDatabase.use_index``, ``database_search: ivf``):
faiss's IVF over inner products, its keys stored as float16 in the cells, with an HNSW graph over the
cells' centres.

The entries are split into cells of about ``cell_size`` around k-means centres, and a query reads only
its ``probes`` nearest cells, so its cost stays about the same however many entries there are
(docs/results/bench/scale.md: recall of the exact 24 nearest >= 0.98 from 1x to 64x). A query is
bound by the memory it reads once the keys no longer fit the CPU's cache: float16 keys read half the
bytes of float32 ones for the same cells, which took a query at 64x from 2.5x to 1.7x the time of one
at 1x, with the same recall (0.9825 against 0.9826 at 64x, 0.9994 against 0.9997 at 1x). A unit key's
float16 rounding (at most 2^-11 of each component) is below the int8 rounding the checkpoint stores.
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
    index = faiss.IndexIVFScalarQuantizer(centres, dim, cells, faiss.ScalarQuantizer.QT_fp16,
                                          faiss.METRIC_INNER_PRODUCT)
    # k-means on evenly spaced entries, at most INDEX_TRAIN_PER_CELL a cell
    index.train(keys[:: max(1, len(keys) // (cells * INDEX_TRAIN_PER_CELL))])
    index.add(keys)
    index.nprobe = min(int(probes), cells)
    centres.hnsw.efSearch = max(64, 2 * index.nprobe)
    faiss.omp_set_num_threads(1)  # queries: one thread, as every search of the node
    return index
