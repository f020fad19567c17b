"""Garment / table segmentation: a colour GMM of the table, refined by GrabCut (paper §III).

:class:`TableModel` is a Gaussian mixture (OpenCV ``cv2.ml.EM``) of the table's colour, trained
once on pixels of the empty table (or on any pixels known to be table). :func:`segment` scores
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
      seed: seed of the EM initialisation (OpenCV's RNG).
    """

    def __init__(self, components: int = 3, seed: int = 0):
        self.components = components
        self.seed = seed
        self.em = None
        self.threshold = None

    def fit(self, image, mask=None, *, max_pixels: int = 20000, quantile: float = 0.01) -> TableModel:
        """Train on the table pixels of ``image`` (all of it, or where ``mask``).

        The table/garment threshold is the ``quantile`` of the training pixels' log-likelihood
        (1 %: 99 % of table pixels score above it).
        """
        px = _pixels(image, mask)
        if len(px) < 10 * self.components:
            raise ValueError(f"too few table pixels to train on: {len(px)}")
        rng = np.random.default_rng(self.seed)
        if len(px) > max_pixels:
            px = px[rng.choice(len(px), max_pixels, replace=False)]
        cv2.setRNGSeed(self.seed)
        em = cv2.ml.EM_create()
        em.setClustersNumber(self.components)
        em.setCovarianceMatrixType(cv2.ml.EM_COV_MAT_GENERIC)
        em.setTermCriteria((cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-4))
        em.trainEM(px)
        self.em = em
        self.threshold = float(np.quantile(self.log_likelihood_of(px), quantile))
        return self

    def log_likelihood_of(self, px: np.ndarray) -> np.ndarray:
        if self.em is None:
            raise RuntimeError("TableModel is not trained: call fit() first")
        ll = np.empty(len(px), np.float64)
        step = 65536
        for i in range(0, len(px), step):
            r = self.em.predict2(px[i : i + step])[0]
            ll[i : i + step] = np.asarray(r)[:, 0]
        return ll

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
