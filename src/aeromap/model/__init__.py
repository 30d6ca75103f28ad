"""Multicopter model: parameters, nonlinear dynamics, linearization, regulator (thesis ch. 4)."""
