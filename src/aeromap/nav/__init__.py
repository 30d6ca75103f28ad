"""Navigation: trajectory estimation and the statistics it needs (pure math on arrays)."""
