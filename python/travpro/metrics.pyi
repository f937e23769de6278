from ._travpro import (
    auroc as auroc,
)
from ._travpro import (
    coverage as coverage,
)
from ._travpro import (
    pairwise_accuracy as pairwise_accuracy,
)
from ._travpro import (
    region_score as region_score,
)

__all__ = ["auroc", "coverage", "pairwise_accuracy", "region_score"]
