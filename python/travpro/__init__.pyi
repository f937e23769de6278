from . import metrics as metrics
from ._travpro import (
    Engine as Engine,
    Teacher as Teacher,
    TravproError as TravproError,
    jobs as jobs,
    read_image as read_image,
    write_outputs as write_outputs,
)

__all__ = ["Engine", "Teacher", "TravproError", "jobs", "metrics", "read_image", "write_outputs"]
