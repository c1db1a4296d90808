"""Nonlinear decoupling control of a nonholonomic differential-drive cart."""
