from . import metrics as metrics
from ._travpro import Engine as Engine, Teacher as Teacher, TravproError as TravproError

__all__ = ["Engine", "Teacher", "TravproError", "metrics"]
