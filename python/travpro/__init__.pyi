from . import metrics as metrics
from ._travpro import (
    DeviceLostError as DeviceLostError,
)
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
    decode_image as decode_image,
)
from ._travpro import (
    jobs as jobs,
)
from ._travpro import (
    overlay_png as overlay_png,
)
from ._travpro import (
    read_image as read_image,
)
from ._travpro import (
    write_outputs as write_outputs,
)

__all__ = [
    "DeviceLostError",
    "Engine",
    "Projection",
    "Teacher",
    "TravproError",
    "decode_image",
    "jobs",
    "metrics",
    "overlay_png",
    "read_image",
    "write_outputs",
]
