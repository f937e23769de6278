from ._travpro import (
    auroc as auroc,
    coverage as coverage,
    pairwise_accuracy as pairwise_accuracy,
    region_score as region_score,
)

__all__ = ["auroc", "coverage", "pairwise_accuracy", "region_score"]
