"""Point clouds: georeferencing and evaluation (pure math on arrays)."""
