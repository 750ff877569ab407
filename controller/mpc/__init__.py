"""Adaptive-predictive controller: Kalman filter, RLS identifier, constrained two-station MPC."""
