from . import metrics as metrics
from ._travpro import (
    Engine as Engine,
)
from ._travpro import (
    Projection as Projection,
)
from ._travpro import (
    Teacher as Teacher,
)
from ._travpro import (
    TravproError as TravproError,
)
from ._travpro import (
    jobs as jobs,
)
from ._travpro import (
    read_image as read_image,
)
from ._travpro import (
    write_outputs as write_outputs,
)

__all__ = [
    "Engine",
    "Projection",
    "Teacher",
    "TravproError",
    "jobs",
    "metrics",
    "read_image",
    "write_outputs",
]
