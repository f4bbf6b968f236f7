"""The map's search on the edge: exact (one matrix-vector product) or through the bundle's map
index (faiss), with the same answers where the index finds the exact short list.

The map index is built over the crop descriptors, one row per crop (unit vectors, so cosine
order is L2 order, which a shift (the mean) and a rotation (PCA) keep): the index searches the
leading PCA components of the centred descriptors with an inverted file (8-bit scalar codes: a
quarter of float32's memory, and the short list's order is exact anyway), and a short list is
re-ranked exactly. A place query searches it once per view; the same index answers a one-crop
query and one view alone (the views' agreement), which an index over the place descriptors
ranks poorly at scale. Product quantization was measured and dropped: the map's rows are too
alike for its codes (docs/experiments.md, "A 100k-crop map").
"""
from __future__ import annotations

import numpy as np

from proteus_edge.core.retrieval import l2_normalize, top_k

INDEX_PCA_DIM = 64
INDEX_NPROBE = 16
INDEX_SHORTLIST = 64


def index_layout(n: int, dim: int) -> dict:
    """The index parameters for `n` rows of `dim` values: about 4·sqrt(n) inverted lists, with
    the 39 training rows per list that k-means asks for."""
    nlist = max(1, min(int(4 * np.sqrt(n)), n // 39))
    return {"factory": f"PCA{min(INDEX_PCA_DIM, dim)},IVF{nlist},SQ8",
            "nprobe": min(INDEX_NPROBE, nlist), "shortlist": INDEX_SHORTLIST}


def build_index(rows: np.ndarray, layout: dict, seed: int = 0, max_train: int | None = None):
    """The faiss index over `rows` [M, D] (unit rows), trained on up to 64 rows per inverted
    list (or `max_train`)."""
    import faiss

    rows = np.ascontiguousarray(rows, np.float32)
    index = faiss.index_factory(rows.shape[1], layout["factory"])
    try:
        n_train = 64 * faiss.extract_index_ivf(index).nlist
    except RuntimeError:            # no inverted file (a graph): all rows
        n_train = len(rows)
    n_train = min(n_train, max_train or n_train)
    rng = np.random.default_rng(seed)
    train = rows if len(rows) <= n_train else \
        rows[np.sort(rng.choice(len(rows), n_train, replace=False))]
    index.train(train)
    index.add(rows)
    return index


def build_map_index(desc: np.ndarray, layout: dict | None = None, **kwargs) -> tuple:
    """(index, layout) of the map index over the crop descriptors `desc` [M, D] as stored
    (export's default layout unless one is given)."""
    layout = index_layout(*desc.shape) if layout is None else layout
    return build_index(l2_normalize(desc), layout, **kwargs), {**layout, "over": "crops"}


def write_index(index, path) -> None:
    import faiss

    faiss.write_index(index, str(path))


def read_index(path):
    import faiss

    return faiss.read_index(str(path))


class ExactSearch:
    """Cosine against every row of a unit float32 matrix [M, D]: one matrix-vector product."""

    def __init__(self, matrix: np.ndarray, sims: np.ndarray | None = None):
        self.matrix = matrix
        self.sims = np.empty(len(matrix), np.float32) if sims is None else sims
        self.view_buffer = None     # view_top1's query

    def search(self, q: np.ndarray, k: int):
        """(rows, similarities) of the best `k`, or None when a similarity is not finite."""
        np.dot(self.matrix, q, out=self.sims)
        if not np.isfinite(self.sims).all():
            return None
        return top_k(self.sims, k)

    def best_in(self, rows: np.ndarray) -> tuple:
        """The best of `rows` for the last query searched."""
        row = int(rows[np.argmax(self.sims[rows])])
        return row, float(self.sims[row])

    def best_where(self, mask: np.ndarray) -> tuple:
        """The best row where `mask` [M] holds, for the last query searched."""
        if not mask.any():
            return None, None
        row = int(np.argmax(np.where(mask, self.sims, -np.inf)))
        return row, float(self.sims[row])

    def view_top1(self, view: int, desc: np.ndarray, views: int) -> int | None:
        """The row whose crop at view `view` (of `views`) best matches one view's descriptor
        `desc`, or None for a non-finite one: the search with the other views' parts zero.
        (Overwrites the last query.)"""
        return _top1(self.search(_view_query(self, view, desc, views), 1))


def _view_query(search, view: int, desc: np.ndarray, views: int) -> np.ndarray:
    """A place query holding one view's unit descriptor and zeros elsewhere, in a buffer the
    search object keeps."""
    d = len(desc)
    q = search.view_buffer
    if q is None or len(q) != views * d:
        q = search.view_buffer = np.zeros(views * d, np.float32)
    q[:] = 0.0
    np.multiply(desc, 1.0 / max(float(np.linalg.norm(desc)), 1e-12),
                out=q[view * d:(view + 1) * d])
    return q


def _top1(found) -> int | None:
    return None if found is None else int(found[0][0])


class IndexSearch:
    """Candidates from an index over the place descriptors (bundles exported before the map
    index held crops), re-ranked by their exact cosine: place descriptors of the short list
    alone, made from the map's crop descriptors `desc` [M, D] (as stored) and their view
    partners [M, V] (core/views.py), so a re-ranked similarity is the exact search's."""

    def __init__(self, index, desc: np.ndarray, partners: np.ndarray, shortlist: int,
                 nprobe: int | None = None, ef_search: int | None = None):
        import faiss

        self.faiss = faiss
        self.index = index
        self.desc = desc
        self.partners = partners
        self.shortlist = int(shortlist)
        self.pretransform = isinstance(index, faiss.IndexPreTransform)
        inner = faiss.downcast_index(index.index) if self.pretransform else index
        # an inverted file (nprobe of its lists), else an HNSW graph (ef_search)
        self.nlist = inner.nlist if hasattr(inner, "nlist") else None
        self.nprobe = int(nprobe or 1)
        self.ef_search = int(ef_search or max(2 * self.shortlist, 64))
        self.params = self._params(None, self.nprobe)
        self._q = None
        self._last = None           # the last search's short list and exact similarities
        self._selectors: dict = {}
        self.view_buffer = None     # view_top1's query (the place index)

    def _params(self, selector, nprobe: int):
        f = self.faiss
        extra = {} if selector is None else {"sel": selector}
        inner = f.SearchParametersIVF(nprobe=int(nprobe), **extra) if self.nlist is not None \
            else f.SearchParametersHNSW(efSearch=self.ef_search, **extra)
        return f.SearchParametersPreTransform(index_params=inner) if self.pretransform else inner

    def _selector_params(self, ids: np.ndarray) -> tuple:
        """(search parameters over every inverted list, the index rows `ids` alone; what they
        point to, which the caller keeps alive with them)."""
        ids = np.ascontiguousarray(ids, np.int64)
        sel = self.faiss.IDSelectorBatch(len(ids), self.faiss.swig_ptr(ids))
        return self._params(sel, self.nlist or 1), (ids, sel)

    def exact(self, rows: np.ndarray, q: np.ndarray, parts: np.ndarray | None = None
              ) -> np.ndarray:
        """The exact cosines of `rows`: core/views.place_descriptors' arithmetic on those rows
        alone, in float32 (it agrees with the whole map's to ~1e-7). `parts` [K, V]: the crops
        to describe them by instead of their view partners."""
        parts = self.partners[rows] if parts is None else parts
        u = self.desc[np.maximum(parts, 0)].astype(np.float32)              # [K, V, D]
        u *= ((parts >= 0) / np.maximum(np.linalg.norm(u, axis=2), 1e-12))[:, :, None]
        u = u.reshape(len(rows), -1)
        return (u @ q) / np.maximum(np.linalg.norm(u, axis=1), 1e-12)

    def _candidates(self, q: np.ndarray, params) -> np.ndarray:
        _, found = self.index.search(q[None], self.shortlist, params=params)
        return found[0][found[0] >= 0]

    def _scored(self, q: np.ndarray, params):
        """(candidate rows, their exact similarities), or None."""
        cand = self._candidates(q, params)
        if not len(cand):
            return None
        sims = self.exact(cand, q).astype(np.float32)
        return (cand, sims) if np.isfinite(sims).all() else None

    @staticmethod
    def _best(scored, k: int):
        """The best `k` of `_scored`'s (rows, similarities), best first, or None."""
        if scored is None:
            return None
        order = np.argsort(-scored[1], kind="stable")[:k]
        return scored[0][order], scored[1][order]

    def _ranked(self, q: np.ndarray, k: int, params):
        return self._best(self._scored(q, params), k)

    def search(self, q: np.ndarray, k: int):
        q = np.ascontiguousarray(q, np.float32)
        self._q, self._last = q, None
        if not np.isfinite(q).all():
            return None
        self._last = self._scored(q, self.params)
        return self._best(self._last, k)

    def best_where(self, mask: np.ndarray) -> tuple:
        """The best row where `mask` [M] holds among the last search's short list, exactly
        ranked, or (None, None): a row as similar as the query's best ones is on it (the map
        bench checks the decisions taken on it against exact search)."""
        if self._last is None:
            return None, None
        cand, sims = self._last
        keep = mask[cand]
        if not keep.any():
            return None, None
        i = int(np.argmax(np.where(keep, sims, -np.inf)))
        return int(cand[i]), float(sims[i])

    def _best_in_params(self, rows: np.ndarray) -> tuple:
        return self._selector_params(rows)

    def best_in(self, rows: np.ndarray) -> tuple:
        """The best of `rows` for the last query: every inverted list, those rows alone. The
        selector is kept per `rows` array (the caller's deck lists), held with it so that its
        id stays its own."""
        key = id(rows)
        if key not in self._selectors:
            self._selectors[key] = (*self._best_in_params(rows), rows)
        got = self._ranked(self._q, 1, self._selectors[key][0])
        if got is None:
            return None, None
        return int(got[0][0]), float(got[1][0])

    # as ExactSearch's, through the place index (whose ranking of a query with views left out
    # misses the exact top-1 at scale: docs/experiments.md)
    view_top1 = ExactSearch.view_top1


class CropIndexSearch(IndexSearch):
    """Place search through the map index over the crop descriptors: each view of the query
    searches it, and the rows whose crop at that view is on the view's short list are the
    candidates, re-ranked by the exact place cosine. With partners [M, 1] it is the one-crop
    search."""

    def __init__(self, index, desc: np.ndarray, partners: np.ndarray, shortlist: int,
                 nprobe: int | None = None, ef_search: int | None = None):
        super().__init__(index, desc, partners, shortlist, nprobe, ef_search)
        # inverse[v, c]: the row whose crop at view v is crop c (-1: none)
        self.inverse = np.full((partners.shape[1], len(desc)), -1, np.int32)
        for v in range(partners.shape[1]):
            has = partners[:, v] >= 0
            self.inverse[v, partners[has, v]] = np.flatnonzero(has)
        self.dim = desc.shape[1]

    def _candidates(self, q: np.ndarray, params) -> np.ndarray:
        """`params`: one search's parameters, or one per view."""
        parts = q.reshape(-1, self.dim)
        rows = []
        for v, part in enumerate(parts):
            norm = float(np.linalg.norm(part))
            if norm == 0.0:
                continue            # a view the query does not have
            p = params[v] if isinstance(params, list) else params
            _, found = self.index.search((part / norm)[None], self.shortlist, params=p)
            r = self.inverse[v, found[0][found[0] >= 0]]
            rows.append(r[r >= 0])
        return np.unique(np.concatenate(rows)) if rows else np.empty(0, np.int64)

    def _best_in_params(self, rows: np.ndarray) -> tuple:
        # per view, the crops of `rows` at that view alone
        got = [self._selector_params(np.unique(c[c >= 0])) for c in self.partners[rows].T]
        return [g[0] for g in got], got

    def view_top1(self, view: int, desc: np.ndarray, views: int) -> int | None:
        q = np.ascontiguousarray(desc, np.float32)
        norm = float(np.linalg.norm(q))
        if not np.isfinite(norm) or norm == 0.0:
            return None
        _, found = self.index.search((q / norm)[None], self.shortlist, params=self.params)
        crops = found[0][found[0] >= 0]
        crops = crops[self.inverse[view, crops] >= 0]
        if not len(crops):
            return None
        sims = self.exact(crops, q / norm, parts=crops[:, None])
        return int(self.inverse[view, crops[np.argmax(sims)]])
