"""Adaptive-predictive controller: Kalman filter, RLS identifier, constrained MPC of every station."""
