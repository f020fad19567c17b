"""Garment / table segmentation: a colour GMM of the table, refined by GrabCut (paper §III).

:class:`TableModel` is a Gaussian mixture of the table's colour (full covariances, k-means
initialisation by ``cv2.kmeans``, then EM; OpenCV 5 moved its ``ml`` module out of the main
package, so the few lines of EM are here), trained once on pixels of the empty table (or on any
pixels known to be table). :func:`segment` scores
every pixel's table log-likelihood, marks the unlikely ones as probable garment and the likely
ones as probable table (sure table where the likelihood is high, sure garment where it is very
low), and lets ``cv2.grabCut`` refine that mask on the image; the largest garment component
(and holes inside it) is kept.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["TableModel", "segment"]


def _pixels(image, mask=None) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 BGR/RGB, got {img.shape} {img.dtype}")
    px = img.reshape(-1, 3).astype(np.float32)
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != img.shape[:2]:
            raise ValueError(f"mask {m.shape} does not match image {img.shape[:2]}")
        px = px[m.ravel()]
    return px


class TableModel:
    """A colour Gaussian mixture of the table.

    Args:
      components: mixture components (3).
      seed: seed of the k-means initialisation and of the pixel subsample.
      iterations: EM iterations.
    """

    def __init__(self, components: int = 3, seed: int = 0, iterations: int = 50):
        self.components = components
        self.seed = seed
        self.iterations = iterations
        self.weights = self.means = self.covs = None
        self.threshold = None

    def fit(self, image, mask=None, *, max_pixels: int = 20000, quantile: float = 0.01) -> TableModel:
        """Train on the table pixels of ``image`` (all of it, or where ``mask``).

        The table/garment threshold is the ``quantile`` of the training pixels' log-likelihood
        (1 %: 99 % of table pixels score above it).
        """
        px = _pixels(image, mask).astype(np.float64)
        k = self.components
        if len(px) < 10 * k:
            raise ValueError(f"too few table pixels to train on: {len(px)}")
        rng = np.random.default_rng(self.seed)
        if len(px) > max_pixels:
            px = px[rng.choice(len(px), max_pixels, replace=False)]
        cv2.setRNGSeed(self.seed)
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 0.1)
        _, labels, centres = cv2.kmeans(px.astype(np.float32), k, None, crit, 3, cv2.KMEANS_PP_CENTERS)
        labels = labels.ravel()
        reg = 1.0 * np.eye(3)  # (grey levels)²: keeps flat colour clusters well conditioned
        resp = np.eye(k)[labels]
        for _ in range(self.iterations):
            nk = resp.sum(0) + 1e-9
            self.weights = nk / nk.sum()
            self.means = (resp.T @ px) / nk[:, None]
            diff = px[:, None, :] - self.means[None]
            self.covs = np.einsum("nk,nki,nkj->kij", resp, diff, diff) / nk[:, None, None] + reg
            ll_k = self._component_ll(px)
            top = ll_k.max(1, keepdims=True)
            resp = np.exp(ll_k - top)
            resp /= resp.sum(1, keepdims=True)
        self.threshold = float(np.quantile(self.log_likelihood_of(px), quantile))
        return self

    def _component_ll(self, px):
        inv = np.linalg.inv(self.covs)
        _, logdet = np.linalg.slogdet(self.covs)
        diff = px[:, None, :] - self.means[None]
        maha = np.einsum("nki,kij,nkj->nk", diff, inv, diff)
        return np.log(self.weights)[None] - 0.5 * (maha + logdet[None] + 3 * np.log(2 * np.pi))

    def log_likelihood_of(self, px: np.ndarray) -> np.ndarray:
        if self.means is None:
            raise RuntimeError("TableModel is not trained: call fit() first")
        px = np.asarray(px, np.float64)
        out = np.empty(len(px))
        step = 65536
        for i in range(0, len(px), step):
            ll_k = self._component_ll(px[i : i + step])
            top = ll_k.max(1)
            out[i : i + step] = top + np.log(np.exp(ll_k - top[:, None]).sum(1))
        return out

    def log_likelihood(self, image) -> np.ndarray:
        """``(H, W)`` table log-likelihood of every pixel."""
        h, w = np.asarray(image).shape[:2]
        return self.log_likelihood_of(_pixels(image)).reshape(h, w)


def segment(image, table: TableModel, *, iterations: int = 3, margin: float = 6.0) -> np.ndarray:
    """``(H, W)`` bool garment mask of an image of a garment on the table.

    Args:
      image: ``(H, W, 3)`` uint8, the channel order the table model was trained in.
      table: a trained :class:`TableModel`.
      iterations: GrabCut iterations (0: the GMM's mask alone).
      margin: log-likelihood margin around the table threshold: more than ``margin`` above is
        sure table, more than ``margin`` below sure garment; in between GrabCut decides.
    """
    img = np.ascontiguousarray(image)
    ll = table.log_likelihood(img)
    t = table.threshold
    gc = np.full(ll.shape, cv2.GC_PR_BGD, np.uint8)
    gc[ll < t] = cv2.GC_PR_FGD
    gc[ll < t - margin] = cv2.GC_FGD
    gc[ll > t + margin] = cv2.GC_BGD
    has_fg = np.isin(gc, (cv2.GC_FGD, cv2.GC_PR_FGD)).any()
    has_bg = np.isin(gc, (cv2.GC_BGD, cv2.GC_PR_BGD)).any()
    if iterations and has_fg and has_bg:
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        cv2.setRNGSeed(table.seed)
        cv2.grabCut(img, gc, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    fg = np.isin(gc, (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    if n <= 1:
        return np.zeros(ll.shape, bool)
    keep = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    mask = (labels == keep).astype(np.uint8)
    # fill holes: background components that do not touch the border
    inv = 1 - mask
    n2, lab2, st2, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    H, W = mask.shape
    for k in range(1, n2):
        x, y, w, h = st2[k, :4]
        if x > 0 and y > 0 and x + w < W and y + h < H:
            mask[lab2 == k] = 1
    return mask.astype(bool)
