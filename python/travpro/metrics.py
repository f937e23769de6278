"""The paper's metrics over numpy arrays, computed by the library travpro's CLI uses.

- auroc(scores, labels): exact AUROC (ties half), float32 scores, bool labels.
- coverage(mask, grid): a pixel mask pooled to the grid (adaptive average pooling).
- region_score(d, mask): Σ c·d / Σ c over a region, None for an empty one (as `travpro eval`).
- pairwise_accuracy(pos, neg): fraction of pairs with pos > neg (ties are wrong).
"""

from ._travpro import auroc, coverage, pairwise_accuracy, region_score

__all__ = ["auroc", "coverage", "pairwise_accuracy", "region_score"]
